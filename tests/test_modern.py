"""bnsae.modern: GR-ConvNet and GG-CNN (shapes, targets, decoding, training, crops, errors)."""
import math

import numpy as np
import pytest
import torch

from bnsae.metrics import angle_difference
from bnsae.modern import (GGCNN, GRConvNet, build_net, decode_angle, decode_grasps, encode_angle, grasp_maps,
                          map_loss, modern_config, modern_detection)
from bnsae.metrics import ranked_figures as judge
from bnsae.modern.pipeline import Prepared, apply_affine, crop_affine, fill_depth, rects_to_image
from bnsae.modern.settings import CI, PAPER
from bnsae.modern.train import train_net, training_sample
from bnsae.rectangles import rect_params, rects_from_params

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# --------------------------------------------------------------------------- networks
@pytest.mark.parametrize("net, c, size", [(GRConvNet, 4, 224), (GGCNN, 1, 300)], ids=["grconvnet", "ggcnn"])
def test_networks_give_four_maps_of_the_input_size(net, c, size):
    torch.manual_seed(0)
    m = net().eval()
    with torch.no_grad():
        y = m(torch.randn(2, c, size, size))
    assert y.shape == (2, 4, size, size) and torch.isfinite(y).all()


def test_ggcnn_has_the_papers_parameter_count():
    # Morrison et al.: about 62k parameters; the layer sizes here give 62,420
    assert sum(p.numel() for p in GGCNN().parameters()) == 62420
    # GR-ConvNet: five residual blocks of two 3x3 convs at 128 channels
    g = GRConvNet()
    assert len(g.residual) == 5 and g.residual[0].c1.weight.shape == (128, 128, 3, 3)


def test_unknown_method_is_an_error():
    with pytest.raises(ValueError, match="unknown modern method 'resnet'"):
        build_net("resnet")


# --------------------------------------------------------------------------- targets
def test_target_maps_light_the_centre_third_only():
    # opening 30 px along x, plates 12 px along y, centred at (20, 15): the centre third
    # spans |x - 20| <= 5, |y - 15| <= 6
    rect = rects_from_params(20.0, 15.0, 0.0, 30.0, 12.0)
    m = grasp_maps(rect, 40, width_scale=150.0).numpy()
    ys, xs = np.mgrid[0:40, 0:40]
    lit = (np.abs(xs - 20) <= 5) & (np.abs(ys - 15) <= 6)
    assert lit.sum() == 11 * 13
    np.testing.assert_array_equal(m[0], lit.astype(np.float32))
    np.testing.assert_allclose(m[1][lit], 1.0)                   # cos 2*0
    np.testing.assert_allclose(m[2][lit], 0.0, atol=1e-7)        # sin 2*0
    np.testing.assert_allclose(m[3][lit], 0.2)                   # 30 / 150
    assert (m[:, ~lit] == 0).all()


def test_target_maps_of_a_turned_rectangle_and_the_later_one_wins():
    # the same rectangle turned by 90 degrees: the third now spans |y - 20| <= 5, |x - 20| <= 6
    a = rects_from_params(20.0, 20.0, math.pi / 2, 30.0, 12.0)
    m = grasp_maps(a, 40).numpy()
    assert m[0, 20, 26] == 1 and m[0, 20, 27] == 0 and m[0, 25, 20] == 1 and m[0, 26, 20] == 0
    np.testing.assert_allclose(m[1][m[0] > 0], -1.0, atol=1e-6)  # cos(pi) = -1
    b = rects_from_params(20.0, 20.0, 0.0, 60.0, 4.0)           # overlaps a; drawn after it
    m2 = grasp_maps(np.concatenate([a, b]), 40).numpy()
    np.testing.assert_allclose(m2[3, 20, 20], 60 / 150)
    np.testing.assert_allclose(m2[3, 24, 20], 30 / 150)         # only a covers (x=20, y=24)


def test_angle_encoding_round_trip_modulo_pi():
    theta = torch.linspace(-3.1, 3.1, 41)
    back = decode_angle(*encode_angle(theta))
    assert np.all(angle_difference(back.numpy(), theta.numpy()) < 1e-5)
    assert (back > -math.pi / 2 - 1e-6).all() and (back <= math.pi / 2 + 1e-6).all()


# --------------------------------------------------------------------------- decoding
def _two_peak_maps(size=48):
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    q = 0.9 * np.exp(-((xs - 12) ** 2 + (ys - 14) ** 2) / 8) + 0.6 * np.exp(-((xs - 34) ** 2 + (ys - 30) ** 2) / 8)
    theta = np.where(xs < size / 2, math.pi / 6, -math.pi / 4)
    width = np.where(xs < size / 2, 0.2, 0.1)
    return torch.from_numpy(np.stack([q, np.cos(2 * theta), np.sin(2 * theta), width]).astype(np.float32))


def test_grasps_decoded_at_the_two_peaks_best_first():
    g = decode_grasps(_two_peak_maps(), width_scale=150.0, quality_sigma=1.0, angle_sigma=1.0, width_sigma=1.0,
                      min_distance=5, threshold=0.2, num=5)
    assert len(g["cx"]) == 2
    np.testing.assert_allclose(np.c_[g["cx"], g["cy"]], [[12, 14], [34, 30]])
    np.testing.assert_allclose(g["theta"], [math.pi / 6, -math.pi / 4], atol=1e-5)
    np.testing.assert_allclose(g["width"], [30, 15], rtol=1e-4)
    np.testing.assert_allclose(g["height"], g["width"] / 2)
    assert g["quality"][0] > g["quality"][1] > 0.2
    rects = rects_from_params(g["cx"], g["cy"], g["theta"], g["width"], g["height"])
    cx, cy, th, w, h = rect_params(rects)
    np.testing.assert_allclose(th, [math.pi / 6, -math.pi / 4], atol=1e-5)


def test_the_threshold_drops_weak_peaks_but_keeps_one():
    maps = _two_peak_maps()
    g = decode_grasps(maps, min_distance=5, threshold=0.7, quality_sigma=0, angle_sigma=0, width_sigma=0)
    np.testing.assert_allclose(np.c_[g["cx"], g["cy"]], [[12, 14]])
    maps[0] *= 0.1                                              # nothing above 0.7: the best one alone
    g = decode_grasps(maps, min_distance=5, threshold=0.7, quality_sigma=0, angle_sigma=0, width_sigma=0)
    np.testing.assert_allclose(np.c_[g["cx"], g["cy"]], [[12, 14]])


def test_judge_ranks_top1_top5_and_ceiling():
    pos = rects_from_params(50.0, 50.0, 0.0, 40.0, 20.0)
    far = rects_from_params(200.0, 200.0, 0.0, 40.0, 20.0)
    j = judge(np.concatenate([far, pos]), pos)
    assert not j["correct"] and j["top5"] and j["oracle"] and j["first_correct_rank"] == 1


# --------------------------------------------------------------------------- crops and targets
def _fake_image(seed=0):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    depth = (0.7 + 0.01 * rng.random((480, 640))).astype(np.float32)
    pos = rects_from_params([300.0, 330.0], [240.0, 250.0], [0.3, -1.0], [50.0, 40.0], [20.0, 20.0])
    return Prepared(1, rgb, depth, pos, {"object": (310.0, 245.0), "gt": tuple(pos.reshape(-1, 2).mean(0))})


def test_crop_affine_round_trip_and_clipping():
    M = crop_affine((300, 200), 224, 112, (480, 640), rot=math.pi / 2, zoom=0.7)
    r = rects_from_params(310.0, 190.0, 0.4, 40.0, 20.0)
    np.testing.assert_allclose(rects_to_image(M, apply_affine(M, r)), r, atol=1e-9)
    # the centre is kept 112 px from the edges: a crop asked at (5, 5) is centred at (112, 112)
    M = crop_affine((5, 5), 224, 224, (480, 640))
    np.testing.assert_allclose(apply_affine(M, np.array([112.0, 112.0])), [111.5, 111.5])


def test_targets_of_an_augmented_crop_decode_back_to_the_positives():
    """The pipeline end to end without a network: the target maps as predictions pass the metric."""
    p = _fake_image()
    cfg = PAPER
    rng = np.random.default_rng(3)
    for method in ("grconvnet", "ggcnn"):
        for r in (None, rng, rng):
            x, y, M = training_sample(p, method, cfg, "gt", r)
            assert x.shape == ((4 if method == "grconvnet" else 1), cfg.input_px(method), cfg.input_px(method))
            px = cfg.input_px(method) / cfg.crop(method)
            g = decode_grasps(y, cfg.width_scale * px, 2 * px, 2 * px, px, max(1, round(20 * px)), 0.2, 5)
            rects = rects_to_image(M, rects_from_params(g["cx"], g["cy"], g["theta"], g["width"], g["height"]))
            assert judge(rects, p.pos)["correct"]


def test_fill_depth_fills_holes_and_rejects_an_empty_image():
    d = np.full((20, 20), 0.8, np.float32)
    d[5:8, 5:8] = 0
    f = fill_depth(d)
    np.testing.assert_allclose(f, 0.8, atol=1e-5)
    with pytest.raises(ValueError, match="no valid pixel"):
        fill_depth(np.zeros((4, 4), np.float32))


# --------------------------------------------------------------------------- training
@pytest.mark.parametrize("method, size", [("grconvnet", 16), ("ggcnn", 36)])
def test_a_few_adam_steps_lower_the_loss(method, size):
    torch.manual_seed(0)
    net = build_net(method)
    c = 4 if method == "grconvnet" else 1
    x = torch.randn(2, c, size, size)
    y = torch.stack([grasp_maps(rects_from_params(size / 2, size / 2, 0.5, size / 2, size / 4), size),
                     grasp_maps(rects_from_params(size / 3, size / 2, -0.5, size / 3, size / 4), size)])
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(10):       # (GR-ConvNet's first Adam step overshoots: batch norm on 2 crops)
        loss = map_loss(method, net(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert max(losses[-3:]) < 0.9 * losses[0]


def test_train_net_records_a_validation_curve_and_is_deterministic():
    imgs = [_fake_image(s) for s in range(3)]
    a, hist = train_net("ggcnn", imgs[:2], imgs[2:], CI, "object", seed=1, device="cpu")
    b, _ = train_net("ggcnn", imgs[:2], imgs[2:], CI, "object", seed=1, device="cpu")
    assert [h["epoch"] for h in hist] == list(range(1, CI.epochs("ggcnn") + 1))
    assert all(np.isfinite(h["val_loss"]) and np.isfinite(h["train_loss"]) for h in hist)
    for pa, pb in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb)


def test_ci_profile_shrinks_the_budget_and_quick_is_the_notebooks():
    from bnsae.modern.settings import QUICK
    assert modern_config().crops("ggcnn") < PAPER.crops("ggcnn")
    assert PAPER.crops("grconvnet") == 60 * 40 * 8 and round(PAPER.release_ratio("grconvnet")) == 21
    assert PAPER.crops("ggcnn") == 60 * 120 * 8 and round(PAPER.release_ratio("ggcnn")) == 7
    assert PAPER.input_px("grconvnet") == 56 and PAPER.input_px("ggcnn") == 72      # 224 / 4; 300 / 4 to a 12 multiple
    assert modern_config("paper") is PAPER and modern_config("paper", "quick") is QUICK
    assert QUICK.release_ratio("grconvnet") == 625 and QUICK.input_px("ggcnn") == PAPER.input_px("ggcnn")
    assert modern_config("ci", "quick") is modern_config("ci") is CI          # one tiny budget under CI
    assert QUICK.fields("grconvnet") != PAPER.fields("grconvnet")             # separate cache entries


def test_each_network_has_its_own_epochs_keyed_as_epochs():
    """A budget check's settings (with_epochs) move only that network's cache key, and the key
    names the epochs the same way for both networks."""
    short = PAPER.with_epochs("grconvnet", 30)
    assert short.epochs("grconvnet") == 30 and short.epochs("ggcnn") == PAPER.epochs("ggcnn")
    assert short.fields("grconvnet") == {**PAPER.fields("grconvnet"), "epochs": 30}
    assert short.fields("ggcnn") == PAPER.fields("ggcnn")
    assert "grconvnet_epochs" not in PAPER.fields("grconvnet") and "ggcnn_epochs" not in PAPER.fields("grconvnet")
    assert short.crops("grconvnet") == 30 * PAPER.grconvnet_batches_per_epoch * PAPER.batch
    with pytest.raises(ValueError, match="unknown modern budget 'long'"):
        modern_config("paper", "long")


# --------------------------------------------------------------------------- the experiment
def test_unknown_crop_protocol_is_an_error(synth_root):
    from bnsae.data.cornell import load_dataset
    with pytest.raises(ValueError, match="unknown crop protocol 'centre'"):
        modern_detection(load_dataset(synth_root), "ggcnn", crop="centre")


@pytest.mark.real_data
def test_modern_detection_on_the_real_sample_in_the_ci_profile(real_ds):
    per_image, summary = modern_detection(real_ds, "ggcnn", folds=2, crop="object", progress=False)
    assert len(per_image) == summary["images"] == 61 and set(per_image["fold"]) == {0, 1}
    for col in ("method", "detector", "image_id", "object_id", "object_name", "fold", "correct", "top5", "oracle",
                "best_iou", "score", "n_candidates", "seconds", "top"):
        assert col in per_image.columns
    assert summary["detector"] == "object-crop" and len(summary["val_curve"]) == 2
    assert 0 <= summary["accuracy_mean"] <= summary["top5_mean"] <= summary["oracle_mean"] <= 1
    again, _ = modern_detection(real_ds, "ggcnn", folds=2, crop="object", progress=False)    # from the cache
    assert again["correct"].tolist() == per_image["correct"].tolist()


# --------------------------------------------------------------------------- the comparison and its report
def test_training_subset_is_seeded_nested_in_the_fold_and_shared_by_methods():
    from bnsae.modern.evaluate import run_folds, training_subset
    ids = np.arange(100, 149)
    a = training_subset(ids, 15, seed=0, fold=2)
    assert len(a) == 15 and set(a) <= set(ids) and np.all(np.diff(a) > 0)
    np.testing.assert_array_equal(a, training_subset(ids[::-1], 15, seed=0, fold=2))   # order of ids irrelevant
    assert not np.array_equal(a, training_subset(ids, 15, seed=0, fold=3))
    np.testing.assert_array_equal(training_subset(ids, None, 0, 0), ids)
    np.testing.assert_array_equal(training_subset(ids, 80, 0, 0), ids)
    with pytest.raises(ValueError, match="at least 1"):
        training_subset(ids, 0, 0, 0)
    assert run_folds(5, [3, 1, 3]) == [1, 3] and run_folds(3) == [0, 1, 2]
    with pytest.raises(ValueError, match="range\\(5\\)"):
        run_folds(5, [5])


def _row(method, crop, correct, folds, n=None, trained=40.0):
    import pandas as pd
    from bnsae.modern.compare import fold_summary
    per = pd.DataFrame({"image_id": np.arange(len(correct)), "fold": folds, "correct": correct,
                        "top5": np.ones(len(correct), bool), "oracle": np.ones(len(correct), bool),
                        "seconds": np.full(len(correct), 0.5)})
    return {"method": method, "split": "object", "of_folds": 5, "crop": crop, "train_images_asked": n,
            "trained_images_per_fold": trained, **fold_summary(per), "fold_ids": sorted(set(folds)),
            "per_image": per[["image_id", "fold", "correct", "top5", "oracle"]].astype(int).to_dict("records")}


def test_fold_summary_and_the_paired_gap_by_hand():
    folds = [0] * 4 + [1] * 4
    a = _row("grconvnet", "object", [1, 1, 1, 1, 1, 1, 0, 0], folds)      # folds: 100%, 50%
    b = _row("sae+bnsae", "search", [0, 0, 1, 1, 0, 0, 0, 0], folds)      # folds: 50%, 0%
    assert a["accuracy_mean"] == 0.75 and a["accuracy_std"] == 0.25 and a["per_fold"] == [1.0, 0.5]
    assert a["seconds_per_image"] == 0.5 and a["folds"] == 2
    from bnsae.modern.compare import paired_gap
    g = paired_gap([a, b], "grconvnet/object", "sae+bnsae/search", n_boot=500)
    assert g["estimate"] == pytest.approx(50.0) and g["units"] == 8
    assert g["low"] > 0 and g["verdict"] == "a above b"                   # a wins on 4 images, loses on none
    with pytest.raises(ValueError, match="labelled 'ggcnn/object'"):
        paired_gap([a, b], "ggcnn/object", "sae+bnsae/search")


def test_turn_sentence_reads_the_intervals():
    from bnsae.modern.compare import turn_sentence
    g = lambda n, lo, hi: {"train_images": n, "low": lo, "high": hi}             # noqa: E731
    assert "ahead of sae+bnsae at every size" in turn_sentence([g(15, 1, 5), g(30, 2, 9)])
    assert "sae+bnsae is ahead of grconvnet at every size" in turn_sentence([g(15, -9, -1), g(30, -5, -2)])
    assert "ahead of sae+bnsae at 30 training" in turn_sentence([g(15, -9, 3), g(30, 2, 9)])
    assert "not ahead" in turn_sentence([g(15, -9, 3)]) and "not computed" in turn_sentence([])


def test_report_section_from_the_saved_facts(tmp_path):
    import json
    from bnsae.modern.compare import comparison_facts
    from bnsae.modern.report import report_section
    assert "was not run" in report_section(tmp_path)
    folds = [0] * 4 + [1] * 4
    rows = [_row("grconvnet", "object", [1, 1, 1, 1, 1, 1, 0, 0], folds),
            _row("sae+bnsae", "search", [0, 0, 1, 1, 0, 0, 0, 0], folds)]
    curve = [_row("grconvnet", "object", [0] * 8, folds, n=15, trained=15.0),
             _row("sae+bnsae", "search", [1] * 8, folds, n=15, trained=15.0)]
    facts = comparison_facts(rows, curve, {"start": 100.0, "end": 300.0}, data="real sample", budget="160 crops")
    assert len(facts["gaps"]) == 1 and facts["curve_gaps"][0]["estimate"] == pytest.approx(-100.0)
    assert "sae+bnsae is ahead of grconvnet at every size measured (15 training" in facts["turn"]
    (tmp_path / "facts").mkdir()
    (tmp_path / "facts" / "modern.json").write_text(json.dumps(facts))
    md = report_section(tmp_path, reference_peak=400.0)
    assert "| 75.0 ± 25.0 |" in md and "| 25.0 ± 25.0 |" in md          # grconvnet and sae+bnsae top-1
    assert "| 0.500 | 0.250 |" in md                                    # 0.5 s x (200 / 400)
    assert "| 96.6 |" in md                                             # GR-ConvNet's object-wise figure
    assert "+50.0 | [+" in md and facts["turn"] in md and "160 crops" in md
    assert "benchmarks/modern.json" in md                                # the committed full-budget block


def test_benchmark_facts_read_the_stored_rows_and_the_report_shows_them(tmp_path):
    import json
    from bnsae.modern.compare import benchmark_facts, load_benchmark
    from bnsae.modern.report import report_section
    folds = [0] * 4 + [1] * 4
    rows = {"object/5/grconvnet/object/all": _row("grconvnet", "object", [1] * 6 + [0, 0], folds),
            "object/5/sae+bnsae/search/all": _row("sae+bnsae", "search", [0] * 8, folds),
            "object/5/grconvnet/object/all/15": _row("grconvnet", "object", [0] * 8, folds, n=15, trained=15.0),
            "object/5/sae+bnsae/search/all/15": _row("sae+bnsae", "search", [1] * 8, folds, n=15, trained=15.0),
            "image/5/ggcnn/object/all": {**_row("ggcnn", "object", [1] * 8, folds), "split": "image",
                                         "train_crops": 28800, "release_ratio": 13.9}}
    rows["object/5/grconvnet/object/all"].update(train_crops=9600, release_ratio=41.7, command="benchmarks/modern.py",
                                                 matmul_peak_gflops={"before": 150.0, "after": 170.0})
    stored = {"root": "sample", "rows": rows, "speed": {"seconds_per_image": {"grconvnet": 0.1, "sae+bnsae": 0.4},
                                                        "images": 8, "repeats": 3,
                                                        "matmul_peak_gflops": {"start": 172.0, "end": 172.0}}}
    f = benchmark_facts(stored)
    assert [r["method"] for r in f["rows"]] == ["sae+bnsae", "grconvnet"]            # BN-SAE first; image-wise left out
    assert {(r["method"], r["train_images_asked"]) for r in f["curve_rows"]} == {
        ("grconvnet", 15), ("sae+bnsae", 15), ("grconvnet", None), ("sae+bnsae", None)}
    assert f["gaps"][0]["estimate"] == pytest.approx(75.0)
    assert [g["train_images"] for g in f["curve_gaps"]] == [15.0, 40.0]
    assert f["matmul_peak_gflops"] == {"start": 150.0, "end": 170.0} and f["commands"] == ["benchmarks/modern.py"]
    assert "9,600 crops a fold (the release's / 42)" in f["budget"]
    path = tmp_path / "modern.json"
    assert load_benchmark(path) is None
    path.write_text(json.dumps(stored))
    md = report_section(tmp_path, reference_peak=344.0, benchmark=path)
    assert "grconvnet 0.100 s, sae+bnsae 0.400 s (at the reference peak: grconvnet 0.050 s" in md
    assert "| 75.0 ± 25.0 |" in md and "was not run" in md                # the benchmark block; no notebook facts
    assert "**Image-wise folds.**" in md and "ggcnn 28,800 crops" in md and "| 100.0 ± 0.0 |" in md
    path.write_text("{")
    with pytest.raises(ValueError, match="modern.json: not valid JSON"):
        load_benchmark(path)


@pytest.mark.real_data
def test_the_detect_command_prints_what_the_experiment_measured(real_ds):
    import json
    import subprocess
    import sys
    _, summary = modern_detection(real_ds, "ggcnn", folds=2, crop="object", progress=False)
    r = subprocess.run([sys.executable, "-m", "bnsae", "--quiet", "detect", "--train", str(real_ds.root),
                        "--method", "ggcnn", "--folds", "2", "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["top1"] == summary["accuracy_mean"] and out["images"] == 61
    _, gt = modern_detection(real_ds, "ggcnn", folds=2, crop="gt", progress=False)
    r = subprocess.run([sys.executable, "-m", "bnsae", "--quiet", "detect", "--train", str(real_ds.root),
                        "--method", "ggcnn", "--folds", "2", "--crop", "gt", "--json"], capture_output=True, text=True)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert r.returncode == 0 and out["detector"] == "gt-crop" and out["top1"] == gt["accuracy_mean"]


def _curve(values):
    return [{"epoch": i + 1, "val_loss": v} for i, v in enumerate(values)]


def test_curve_flatness_compares_the_last_block_with_the_one_before():
    from bnsae.modern.compare import curve_flatness
    falling = _curve([1.0] * 10 + [0.5] * 10 + [0.4] * 10)                 # 0.4 against 0.5: -20%
    assert curve_flatness(falling) == pytest.approx(-20.0)
    assert curve_flatness(_curve([0.3] * 20)) == pytest.approx(0.0)
    assert curve_flatness(_curve([0.2] * 5 + [0.3] * 5), block=5) == pytest.approx(50.0)
    assert np.isnan(curve_flatness(_curve([0.3] * 19)))                     # fewer than two blocks


def test_budget_check_pairs_a_longer_training_with_its_budget_row():
    from bnsae.modern.compare import budget_check, benchmark_facts, label
    folds = [0] * 4 + [1] * 4
    base = {**_row("grconvnet", "object", [0, 0, 0, 0, 1, 1, 0, 0], folds), "train_crops": 9600,
            "release_ratio": 41.7,
            "val_curve": [_curve([0.5] * 10 + [0.4] * 10 + [0.3] * 10)] * 2}
    longer = {**_row("grconvnet", "object", [1, 1, 1, 1, 1, 1, 0, 0], folds), "epochs_asked": 60,
              "train_crops": 19200, "release_ratio": 20.8, "val_curve": [_curve([0.3] * 60)] * 2}
    assert label(longer) == "grconvnet/object (60 epochs)" and label(base) == "grconvnet/object"
    other = _row("ggcnn", "object", [1] * 8, folds)                          # no longer twin: not checked
    (c,) = budget_check([base, longer, other])
    assert (c["short"]["epochs"], c["long"]["epochs"], c["folds"]) == (30, 60, [0, 1])
    assert c["short"]["budget"] and not c["long"]["budget"]
    assert c["short"]["flatness"] == [pytest.approx(-25.0)] * 2 and c["long"]["flatness"] == [pytest.approx(0.0)] * 2
    assert c["gap"]["estimate"] == pytest.approx(50.0) and c["gap"]["units"] == 8
    # benchmark_facts keeps the longer row out of the table and the curve, and checks it
    assert c["gap_to_bnsae"] is None                                         # no sae+bnsae row given
    f = benchmark_facts({"rows": {"a": base, "b": longer, "c": {**_row("sae+bnsae", "search", [1] * 8, folds)}}})
    assert f["budget_check"][0]["gap_to_bnsae"]["estimate"] == pytest.approx(-25.0)     # 6 of 8 against 8 of 8
    assert [r["method"] for r in f["rows"]] == ["sae+bnsae", "grconvnet"]
    assert all(not r.get("epochs_asked") for r in f["rows"] + f["curve_rows"])
    assert len(f["budget_check"]) == 1 and f["budget_check"][0]["label"] == "grconvnet/object"
    from bnsae.modern.report import budget_check_table
    md = budget_check_table(f["budget_check"])
    assert "| 60 (19,200 crops, the release's / 21) | 75.0 ± 25.0 | +0%, +0% | +50.0 |" in md
    assert "| -25.0 [" in md
    assert "| `grconvnet/object`, folds 0+1 | 30 (9,600 crops, the release's / 42), the budget | 25.0 ± 25.0 | -25%, -25% |" in md


def test_budget_check_reads_a_shorter_training_against_a_longer_budget():
    """A row trained for fewer epochs than the budget (the record of a shorter budget) is the
    short side of its check: the gap is still longer minus shorter, and the longer, budget
    row is the one compared with sae+bnsae."""
    from bnsae.modern.compare import budget_check
    folds = [0] * 4 + [1] * 4
    budget = {**_row("grconvnet", "object", [1, 1, 1, 0, 1, 1, 1, 0], folds), "train_crops": 19200,
              "release_ratio": 20.8, "val_curve": [_curve([0.3] * 60)] * 2}
    shorter = {**_row("grconvnet", "object", [1, 0, 0, 0, 1, 0, 0, 0], folds), "epochs_asked": 30,
               "train_crops": 9600, "release_ratio": 41.7, "val_curve": [_curve([0.5] * 10 + [0.4] * 20)] * 2}
    image_wise = {**budget, "split": "image"}                                # another split: not its twin
    bnsae = _row("sae+bnsae", "search", [1] * 8, folds)
    same = {**budget, "epochs_asked": 60}                                    # the budget's own epochs: no check
    (c,) = budget_check([shorter, image_wise, budget, bnsae, same])
    assert (c["short"]["epochs"], c["long"]["epochs"]) == (30, 60)
    assert c["long"]["budget"] and not c["short"]["budget"]
    assert c["gap"]["estimate"] == pytest.approx(50.0)                       # 6 of 8 against 2 of 8
    assert c["gap_to_bnsae"]["estimate"] == pytest.approx(-25.0)             # the budget row against 8 of 8
    # a check on some folds reads both rows' top-1 on those folds only
    one = {**shorter, "fold_ids": [1], "per_fold": [0.25], "val_curve": shorter["val_curve"][:1],
           "per_image": [c for c in shorter["per_image"] if c["fold"] == 1]}
    (c1,) = budget_check([one, budget])
    assert c1["folds"] == [1] and c1["long"]["top1"] == pytest.approx(0.75) and c1["short"]["top1"] == 0.25


def test_benchmark_steps_take_an_epoch_count_for_networks_only():
    import importlib.util
    from pathlib import Path
    spec = importlib.util.spec_from_file_location(
        "bench_modern", Path(__file__).resolve().parents[1] / "benchmarks" / "modern.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    s = mod.parse_step("grconvnet/object/0+2/15@60")
    assert (s["method"], s["fold_ids"], s["train_images"], s["epochs"]) == ("grconvnet", [0, 2], 15, 60)
    assert mod.parse_step("sae+bnsae/search/all")["epochs"] is None
    for bad in ("sae+bnsae/search/all@60", "grconvnet/object/all@0", "grconvnet/object/all@x"):
        with pytest.raises(SystemExit, match="@EPOCHS"):
            mod.parse_step(bad)
