"""The noise floor (bnsae.experiments.noise_floor): repeated object-wise folds, paired
bootstrap intervals over images, the decision rule."""
import numpy as np
import pandas as pd
import pytest

from bnsae.data.splits import kfold_indices
from bnsae.experiments import noise_floor as nf


def _table(correct_a, correct_b, repeats=1, n=None):
    """A hand-made per-image table: image i holds n[i] rectangles, correct_x[r][i] of them right."""
    rows = []
    for r in range(repeats):
        ca = np.atleast_2d(correct_a)[r % np.atleast_2d(correct_a).shape[0]]
        cb = np.atleast_2d(correct_b)[r % np.atleast_2d(correct_b).shape[0]]
        for i in range(len(ca)):
            ni = 1 if n is None else n[i]
            rows.append({"method": "a", "repeat": r, "image_id": i, "object_id": i // 2, "fold": i % 2,
                         "n": ni, "accuracy": ca[i]})
            rows.append({"method": "b", "repeat": r, "image_id": i, "object_id": i // 2, "fold": i % 2,
                         "n": ni, "accuracy": cb[i]})
    out = pd.DataFrame(rows)
    out.attrs["metrics"] = ("accuracy",)
    return out


def test_identical_configurations_give_a_zero_width_interval_at_zero():
    rng = np.random.default_rng(0)
    c = rng.integers(0, 2, 30)
    t = _table(c, c, repeats=3)
    d = nf.paired_difference(t, "a", "b")
    assert d["estimate"] == 0.0 and d["low"] == 0.0 and d["high"] == 0.0
    assert d["units"] == 30 and d["repeats"] == 3
    assert nf.decide(d) == "keep (neutral)" and nf.decide(d, simpler=True) == "adopt (neutral, simpler)"


def test_hand_made_table_gives_the_hand_computed_difference():
    # 4 images of 2, 3, 1, 4 rectangles; a gets 2,1,1,4 right, b 1,1,0,4
    # repeat 0: a 8/10, b 6/10 -> +20 points; repeat 1 (a and b swapped on image 0): a 7/10, b 7/10 -> 0
    n = [2, 3, 1, 4]
    t = _table([[2, 1, 1, 4], [1, 1, 1, 4]], [[1, 1, 0, 4], [2, 1, 0, 4]], repeats=2, n=n)
    d = nf.paired_difference(t, "a", "b", n_boot=500)
    assert d["estimate"] == pytest.approx(10.0)        # mean over repeats of (20, 0)
    assert d["n"] == 20 and d["units"] == 4
    assert d["low"] <= d["estimate"] <= d["high"]
    s = nf.method_summary(t, n_boot=200).set_index("method")
    assert s.loc["a", "mean"] == pytest.approx(75.0) and s.loc["b", "mean"] == pytest.approx(65.0)
    assert s.loc["a", "std_repeats"] == pytest.approx(5.0)          # 80 and 70
    # folds of repeat 0 for a: images 0, 2 (3/3) and 1, 3 (5/7); repeat 1: 2/3 and 5/7
    per_fold = np.array([100.0, 500 / 7, 200 / 3, 500 / 7])
    assert s.loc["a", "std_folds"] == pytest.approx(per_fold.std())


def test_a_clear_gain_is_adopted_and_a_clear_loss_rejected():
    rng = np.random.default_rng(1)
    b = (rng.random(200) < 0.6).astype(int)
    a = np.maximum(b, (rng.random(200) < 0.5).astype(int))            # a is right wherever b is, and more
    t = _table(a, b, repeats=2)
    gain = nf.paired_difference(t, "a", "b")
    assert gain["low"] > 0 and nf.decide(gain) == "adopt"
    loss = nf.paired_difference(t, "b", "a")
    assert loss["high"] < 0 and nf.decide(loss) == "reject"
    assert loss["estimate"] == pytest.approx(-gain["estimate"])
    # resampling objects (pairs of images) gives fewer units, a wider interval
    obj = nf.paired_difference(t, "a", "b", unit="object_id")
    assert obj["units"] == 100 and obj["estimate"] == pytest.approx(gain["estimate"])


def test_pairing_keeps_only_images_both_scored_and_names_bad_input():
    t = _table([1, 0, 1, 1], [1, 1, 0, 1])
    t = t.drop(t[(t.method == "b") & (t.image_id == 3)].index)
    d = nf.paired_difference(t, "a", "b", n_boot=100)
    assert d["units"] == 3 and d["estimate"] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="no rows for"):
        nf.paired_difference(t, "a", "c")
    with pytest.raises(ValueError, match="no column"):
        nf.paired_difference(t, "a", "b", metric="top5")
    with pytest.raises(ValueError, match="unit must be"):
        nf.paired_difference(t, "a", "b", unit="fold")


def test_tagged_configurations_pair_and_format():
    t = _table([1, 1, 0, 1], [1, 0, 0, 1])
    both = nf.combine(nf.tagged(t, "on"), nf.tagged(t, "off"))
    diffs = nf.differences(both, [("a [on]", "a [off]"), ("a [on]", "b [on]")], n_boot=100)
    assert list(diffs.estimate) == [0.0, 25.0]
    text = nf.format_differences(diffs)
    assert "a [on] - b [off]" not in text and "a [on] - b [on] accuracy: +25.00 points" in text
    assert "paired bootstrap over 4 images" in text


def test_repeats_use_different_object_groupings():
    objects = np.repeat(np.arange(16), 4)
    folds = [kfold_indices(objects, 5, s) for s in range(3)]
    test_sets = [{frozenset(objects[te]) for _, te in f} for f in folds]
    assert test_sets[0] != test_sets[1] and test_sets[1] != test_sets[2]
    for f in folds:                                  # each repeat: every object held out exactly once
        held = np.concatenate([objects[te] for _, te in f])
        assert sorted(held) == sorted(objects)
    with pytest.raises(ValueError, match="repeats must be"):
        nf.repeated_recognition(None, ["sae-reg"], repeats=0)


def test_benchmark_compares_with_a_previous_json_image_by_image():
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "real_sample.py"
    spec = importlib.util.spec_from_file_location("bench_real_sample", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    t = _table([1, 1, 0, 1], [1, 0, 0, 1], repeats=2)
    before = {"recognition": {"metrics": ["accuracy"], "per_image": t.to_dict(orient="records")}}
    same = mod.compare(before, before)
    assert [(r["a"], r["estimate"], r["low"], r["high"]) for r in same] == [("a [this]", 0.0, 0.0, 0.0),
                                                                              ("b [this]", 0.0, 0.0, 0.0)]
    better = t.assign(accuracy=np.where(t.method == "b", 1, t.accuracy))     # b now right on every image
    after = {"recognition": {"metrics": ["accuracy"], "per_image": better.to_dict(orient="records")}}
    d = {r["a"]: r for r in mod.compare(after, before)}
    assert d["b [this]"]["estimate"] == pytest.approx(50.0) and d["a [this]"]["estimate"] == 0.0


def test_symmetry_profiles_switch_only_the_symmetries():
    import dataclasses

    from bnsae import config
    prof = config.profile("ci")
    ps = nf.symmetry_profiles(prof, {"+shift": ("shift+", "shift-")})
    assert list(ps) == ["off", "train", "train+test", "train+test+shift"]
    got = {n: (p.train.symmetry_train, p.train.symmetry_test) for n, p in ps.items()}
    assert got == {"off": (False, False), "train": (True, False), "train+test": (True, True),
                   "train+test+shift": (True, True)}
    assert ps["train+test+shift"].train.symmetries == tuple(prof.train.symmetries) + ("shift+", "shift-")
    for p in ps.values():                       # everything else is the profile's
        assert p.features == prof.features and p.sae == prof.sae
        assert dataclasses.replace(p.train, symmetries=prof.train.symmetries,
                                   symmetry_train=prof.train.symmetry_train,
                                   symmetry_test=prof.train.symmetry_test) == prof.train
    study = type("S", (), {"prof": prof})()
    other = dataclasses.replace(prof, features=dataclasses.replace(prof.features, size=12))
    with pytest.raises(ValueError, match="changes the features"):
        nf.configurations_recognition(study, ["sae-reg"], {"small": other})


def test_benchmark_ablation_pairs_each_change_with_its_reference():
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "real_sample.py"
    spec = importlib.util.spec_from_file_location("bench_real_sample", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.ablation_pairs(["m"], ["+zoom"]) == [("m [train]", "m [off]"), ("m [train+test]", "m [off]"),
                                                    ("m [train+test]", "m [train]"),
                                                    ("m [train+test+zoom]", "m [train+test]")]
    # detection: the fixed pairs among the methods searched, and each other reading against the literal one
    assert mod.detection_pairs(["sae+bnsae", "sae+bnsae:gate", "sae+bnsae:input-filter"]) == [
        ("sae+bnsae:gate", "sae+bnsae"), ("sae+bnsae:input-filter", "sae+bnsae")]
    assert mod.detection_pairs(["sae+bnsae:gate", "sae+bnsae:input-mask"]) == []
    assert mod.detection_pairs(["sae-reg", "sae+bnsae"]) == [("sae+bnsae", "sae-reg")]


def test_repeated_recognition_counts_per_image_and_sums_training_seconds(monkeypatch):
    def fake(study, methods, k, split, seed, progress):
        # two images (of objects 0 and 1), three rectangles each; fold = image; 10 s a fold in repeat 0
        rows = []
        for m in methods:
            for img, scores in ((0, (0.9, 0.2, 0.7)), (1, (0.4, 0.6, 0.1))):
                for j, s in enumerate(scores):
                    rows.append({"method": m, "image_id": img, "object_id": img, "rect_index": j, "label": 1,
                                 "score": s if seed == 0 else 1.0, "seed": img, "train_seconds": 10.0 + seed})
            rows.append({**rows[-1], "method": f"{m}/svm"})             # another score name: not counted
        return pd.DataFrame(rows)
    monkeypatch.setattr(nf, "cross_validation_predictions", fake)
    t = nf.repeated_recognition(None, ["sae-reg"], k=2, repeats=2)
    r0 = t[t.repeat == 0].set_index("image_id")
    assert list(r0.n) == [3, 3] and list(r0.accuracy) == [2, 1] and list(r0.fold) == [0, 1]
    assert list(t[t.repeat == 1].accuracy) == [3, 3]
    assert t.attrs["train_seconds"] == 2 * 10.0 + 2 * 11.0          # one network a (fold, repeat)


def test_ablation_skip_reason_names_the_cap():
    """Notebook 07's symmetry ablation runs on sets of at most ablation_max_images images and says why
    it skips a larger one."""
    from bnsae import config
    from bnsae.experiments.noise_floor import ablation_skip_reason
    prof = config.profile("paper")
    cap = prof.experiment.ablation_max_images
    assert ablation_skip_reason(cap, prof) is None and ablation_skip_reason(61, prof) is None
    reason = ablation_skip_reason(885, prof)
    assert reason.startswith(f"885 images > ExperimentConfig.ablation_max_images = {cap}")
