"""The evaluator trained for the search (bnsae.mining): what it mines, from which images."""
import numpy as np
import pytest

from bnsae import config, mining, training
from bnsae.data.cornell import load_dataset, rects_from_params
from bnsae.features.symmetries import transform_patch
from bnsae.metrics import rectangle_metric


def test_jitter_stays_within_the_metric_and_moves():
    pos = rects_from_params(np.array([100.0, 300]), np.array([80.0, 200]), np.array([0.2, 1.4]),
                            np.array([40.0, 30]), np.array([20.0, 18]))
    cfg = config.MiningConfig(jitter=20, jitter_px=6, jitter_deg=20, jitter_scale=0.3)
    out = mining.jitter_positives(pos, 20, cfg, np.random.default_rng(0))
    assert 0 < len(out) <= 40
    assert rectangle_metric(out, pos).correct.all()
    assert not np.allclose(out[:1], pos[:1])                        # they do move
    assert len(mining.jitter_positives(pos, 0, cfg, np.random.default_rng(0))) == 0


def test_hard_negatives_are_the_most_confident_failing_windows(synth_root):
    ds = load_dataset(synth_root)
    prof = config.profile("ci")
    rec = next(r for r in ds.records if len(r.pos) and r.has_depth)
    L = mining.search_labels(ds, rec, prof)
    assert len(L.rects) > 20 and L.correct.any() and (~L.correct).any()
    np.testing.assert_array_equal(L.correct, rectangle_metric(L.rects, rec.pos).correct)

    class ByX:                       # a stand-in evaluator: margin = window centre's x
        def margin(self, rgb, depth, rects):
            return rects.mean(1)[:, 0]

    taken = np.zeros(len(L.rects), bool)
    taken[np.flatnonzero(~L.correct)[0]] = True
    pick = mining.hard_negatives(ByX(), ds, L, 5, taken, prof)
    assert len(pick) == 5 and not L.correct[pick].any() and not taken[pick].any()
    x = L.rects.mean(1)[:, 0]
    free = ~L.correct & ~taken
    assert x[pick].min() >= np.sort(x[free])[-5] - 1e-9             # the five highest margins
    assert (np.diff(x[pick]) <= 0).all()


def test_search_evaluator_mines_only_training_images(synth_root, monkeypatch):
    import dataclasses
    ds = load_dataset(synth_root)
    ci = config.profile("ci")
    prof = dataclasses.replace(ci, mining=dataclasses.replace(ci.mining, max_images=None, rounds=1),
                               train=dataclasses.replace(ci.train, symmetry_train=True))
    usable = [r.image_id for r in ds.records if len(r.pos) and r.has_depth]
    train_ids, test_ids = usable[:-4], usable[-4:]
    seen, trained = [], []
    real = mining.search_labels
    monkeypatch.setattr(mining, "search_labels", lambda d, rec, p: seen.append(rec.image_id) or real(d, rec, p))
    real_sym = training.with_symmetries
    monkeypatch.setattr(training, "with_symmetries", lambda *a: trained.append((a[0], real_sym(*a))) or trained[-1][1])
    ev, stats = mining.train_search_evaluator(ds, train_ids, "sae-reg", prof, seed=0, device="cpu")
    assert set(seen) == set(train_ids) and not set(seen) & set(test_ids)
    rows = stats["rows"]
    assert "flips" not in rows                       # the symmetries are the training's, for every row
    # the last round trained on the whole pool and its mirrors and half turn, negatives included (label 0)
    pool, sym = trained[-1]
    n = len(pool.y)
    assert n == stats["n_train"] and len(sym.y) == 4 * n
    y = np.asarray(sym.y)
    neg = np.flatnonzero(np.asarray(pool.y) == 0)
    assert len(neg) > 0 and (y == 0).sum() == 4 * len(neg)
    np.testing.assert_array_equal(y[n + neg], 0)
    np.testing.assert_allclose(np.asarray(sym.x)[n + neg],
                               transform_patch(np.asarray(pool.x)[neg], np.asarray(pool.mask)[neg],
                                               "mirror-cols", prof.features)[0])
    assert rows["labelled"] == sum(len(ds.record(i).pos) + len(ds.record(i).neg) for i in train_ids)
    assert 0 < rows["random-negative"] <= prof.mining.random_negatives * len(train_ids)
    assert 0 < rows["hard-negative-1"] <= prof.mining.hard_negatives * len(train_ids)
    assert len(stats["train_seconds"]) == prof.mining.rounds + 1
    rec = ds.record(test_ids[0])
    m = ev.margin(ds.load_rgb(rec), ds.load_depth(rec), rec.pos)
    assert m.shape == (len(rec.pos),) and np.isfinite(m).all()
    # cached: the second call returns the same detector without searching again
    seen.clear()
    ev2, stats2 = mining.search_evaluator_cached(ds, train_ids, "sae-reg", prof, seed=0, device="cpu")
    ev3, _ = mining.search_evaluator_cached(ds, train_ids, "sae-reg", prof, seed=0, device="cpu")
    assert stats2["rows"] == stats["rows"] and stats2["images_mined"] == stats["images_mined"]
    np.testing.assert_allclose(ev3.margin(ds.load_rgb(rec), ds.load_depth(rec), rec.pos),
                               ev2.margin(ds.load_rgb(rec), ds.load_depth(rec), rec.pos))
    np.testing.assert_allclose(ev2.margin(ds.load_rgb(rec), ds.load_depth(rec), rec.pos), m, rtol=1e-5, atol=1e-5)
    assert len(seen) == len(train_ids)               # the first cached call built once, the second loaded
    # max_images caps the training images searched (a seeded subset of them)
    seen.clear()
    capped = dataclasses.replace(prof, mining=dataclasses.replace(prof.mining, max_images=3, rounds=0))
    _, st = mining.train_search_evaluator(ds, train_ids, "sae-reg", capped, seed=0, device="cpu")
    assert len(seen) == 3 and set(seen) <= set(train_ids) and st["images_mined"] == 3
    assert "hard-negative-1" not in st["rows"]
    assert st["rows"]["labelled"] == rows["labelled"]


def test_detect_command_reports_top5_and_oracle(synth_root):
    from bnsae.experiments.detection import detect_command
    res = detect_command(synth_root, method="sae+bnsae", folds=2, profile="ci", progress=False, detector="paper")
    for k in ("detection_accuracy", "top5_accuracy", "oracle", "images", "per_object", "detector"):
        assert k in res
    assert res["detector"] == "paper"
    assert 0 <= res["detection_accuracy"] <= res["top5_accuracy"] <= res["oracle"] <= 1
    with pytest.raises(ValueError, match="detector must be"):
        detect_command(synth_root, method="sae+bnsae", folds=2, profile="ci", progress=False, detector="magic")


def test_detection_facts_and_report_text_from_a_summary():
    import pandas as pd
    from bnsae.experiments.detection import accuracy_table, detection_facts, detection_verdict
    from bnsae.report import _detection_text
    rows = []
    for d, acc in (("mined", 0.87), ("paper", 0.70)):
        for m in ("sae-reg", "sae+bnsae"):
            a = acc - (0.05 if m == "sae-reg" else 0.0)
            rows.append({"method": m, "detector": d, "split": "image", "folds": 5, "images": 61, "accuracy_mean": a,
                         "accuracy_std": 0.06, "top5_mean": a + 0.05, "top5_std": 0.04, "oracle_mean": 1.0,
                         "oracle_std": 0.0, "mean_best_iou": 0.4, "lenz_recalled": 0.739, "images_per_fold_cap": None})
    summary = pd.DataFrame(rows)
    facts = detection_facts(summary, "image")
    assert facts["detector"] == "mined" and facts["accuracy"]["sae+bnsae"] == [0.87, 0.06]
    assert facts["by_detector"]["paper"]["sae-reg"]["top1"][0] == pytest.approx(0.65)
    text = _detection_text(facts)
    assert "sae+bnsae 87.0 ± 6.0% (top-5 92.0%, ceiling 100.0%)" in text
    assert "87.0% (mined detector), above it" in text and "73.9%" in text
    t = accuracy_table(summary)
    assert list(t["top-1 %"].round(1)) == [82.0, 87.0, 65.0, 70.0]
    low = summary.assign(accuracy_mean=summary.accuracy_mean - 0.3)
    assert "below Lenz" in detection_verdict(low)
    v = detection_verdict(summary.assign(train_images_per_fold=49.0))
    assert "17.0 points above the paper-protocol one" in v and "about 14 times the training images a fold" in v
    worse = summary.assign(accuracy_mean=np.where(summary.detector == "mined", 0.6, 0.7))
    assert "10.0 points below the paper-protocol one" in detection_verdict(worse)   # no "adds -10.0"
    assert "had more training images a fold" in detection_verdict(summary)        # unknown count: no ratio

