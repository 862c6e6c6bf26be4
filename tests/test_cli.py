"""The command line: JSON contracts and one-line errors without tracebacks."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest


def run(*args, env=None):
    e = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "bnsae", "--quiet", *args], capture_output=True, text=True,
                          env=e, timeout=600)


@pytest.mark.parametrize("args,msg", [
    (("data", "check", "/no/such/dir"), "no such folder"),
    (("data", "check", __file__), "is a file"),
    (("data", "chek", "x"), "invalid choice"),
    (("evaluate", "--methods", "shape"), "--train"),
    (("features", "/no/such/dir", "--out", "x.npz"), "no such folder"),
    (("reproduce", "--profile", "nope"), "invalid choice"),
    (("evaluate", "--train", "/", "--methods", "shape,sae+bnsae:bogus"), "unknown reading 'bogus'"),
    (("evaluate", "--train", "/", "--methods", "sae-reg:gate"), "no BN-SAE layer"),
])
def test_errors_are_one_line(args, msg):
    r = run(*args)
    assert r.returncode == 2
    assert msg in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_data_check_json(real_root):
    r = run("data", "check", str(real_root), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert {k: d[k] for k in ("images", "objects", "positive", "negative", "dropped_nan", "no_depth",
                              "empty_files")} == dict(images=61, objects=16, positive=295, negative=175,
                                                      dropped_nan=2, no_depth=0, empty_files=1)


def test_malformed_data_is_one_line(tmp_path, real_root):
    import shutil
    (tmp_path / "01").mkdir()
    for s in ("r.png", "d.tiff", "cpos.txt", "cneg.txt"):
        shutil.copy(real_root / "01" / f"pcd0100{s}", tmp_path / "01")
    (tmp_path / "01" / "pcd0100cneg.txt").write_text("1 2\n3 4\n5 6\n")
    r = run("data", "check", str(tmp_path))
    assert r.returncode == 2 and "pcd0100cneg.txt" in r.stderr and "multiple of 4" in r.stderr
    assert "Traceback" not in r.stderr


def test_synth_features_evaluate(tmp_path):
    root = tmp_path / "syn"
    r = run("data", "synth", str(root), "--images", "14", "--seed", "5", "--pointclouds", "1",
            env={"BNSAE_HOME": str(tmp_path / "home")})
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["images"] == 14 and rep["point_clouds"] == 1
    r = run("features", str(root), "--out", str(tmp_path / "f.npz"), env={"BNSAE_HOME": str(tmp_path / "home")})
    assert r.returncode == 0, r.stderr
    with np.load(tmp_path / "f.npz") as z:
        assert z["X"].shape == (rep["positive"] + rep["negative"], 4032)
        assert set(np.unique(z["y"])) <= {0, 1} and np.isfinite(z["X"]).all()
        assert len(z["image_ids"]) == len(z["object_ids"]) == len(z["y"])
    csv = tmp_path / "pred.csv"
    r = run("evaluate", "--train", str(root), "--methods", "chance,shape", "--seeds", "2", "--profile", "ci",
            "--json", "--predictions", str(csv), env={"BNSAE_HOME": str(tmp_path / "home")})
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for m in ("chance", "shape"):
        assert set(d[m]) >= {"accuracy_mean", "accuracy_std", "accuracies", "shape_hard_accuracy_mean",
                             "train_seconds"}
        assert len(d[m]["accuracies"]) == 2 and 0 <= d[m]["accuracy_mean"] <= 1
    import pandas as pd
    p = pd.read_csv(csv)
    assert list(p.columns) == ["image_id", "rect_index", "label", "method", "seed", "score"]
    assert set(p.method) == {"chance", "shape"} and set(p.seed) == {0, 1}


def test_evaluate_folds_on_real_sample(real_root, tmp_path):
    r = run("evaluate", "--train", str(real_root), "--methods", "shape", "--folds", "5", "--profile", "ci",
            "--json", env={"BNSAE_HOME": str(tmp_path)})
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)["shape"]
    assert len(d["accuracies"]) == 5 and d["protocol"] == "5-fold image-wise"
    assert d["accuracy_mean"] == pytest.approx(np.mean(d["accuracies"]))
    assert d["accuracy_mean"] > 0.7          # shape alone is a strong cue on real Cornell (docs/method.md s.2)
    r = run("evaluate", "--train", str(real_root), "--test", str(real_root), "--methods", "shape", "--folds", "2")
    assert r.returncode == 2 and "exclude each other" in r.stderr
    # --repeats: the same folds repeated with other object groupings, figures with intervals
    r = run("evaluate", "--train", str(real_root), "--methods", "chance,shape", "--folds", "5", "--split", "object",
            "--repeats", "2", "--profile", "ci", "--json", env={"BNSAE_HOME": str(tmp_path)})
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["protocol"].startswith("2 x 5-fold object-wise")
    rows = {m["method"]: m for m in d["methods"]}
    assert set(rows) == {"chance", "shape"} and rows["shape"]["repeats"] == 2 and rows["shape"]["images"] == 61
    assert rows["shape"]["low"] <= rows["shape"]["mean"] <= rows["shape"]["high"]
    (diff,) = d["differences"]
    assert (diff["a"], diff["b"]) == ("shape", "chance") and diff["units"] == 61
    assert diff["estimate"] == pytest.approx(rows["shape"]["mean"] - rows["chance"]["mean"])
    r = run("evaluate", "--train", str(real_root), "--methods", "chance,shape", "--folds", "5", "--split", "object",
            "--repeats", "2", "--profile", "ci", env={"BNSAE_HOME": str(tmp_path)})
    assert r.returncode == 0 and "shape - chance accuracy:" in r.stdout and "paired bootstrap over 61 images" in r.stdout
    for args, msg in ((("--repeats", "2"), "--repeats needs --folds"), (("--folds", "5", "--repeats", "0"),
                                                                        "--repeats must be at least 1")):
        r = run("evaluate", "--train", str(real_root), "--methods", "shape", *args)
        assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run("detect", "--train", str(real_root), "--repeats", "2")
    assert r.returncode == 2 and "--repeats needs --folds" in r.stderr


def test_evaluate_train_on_one_root_test_on_another(real_root, synth_root, tmp_path):
    """--test: train on all of ROOT, test on all of ROOT2, even when their image ids overlap."""
    r = run("evaluate", "--train", str(real_root), "--test", str(synth_root), "--methods", "shape,jiang",
            "--profile", "ci", "--seeds", "1", "--json", env={"BNSAE_HOME": str(tmp_path)})
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    from bnsae.data.cornell import load_dataset
    rep = load_dataset(synth_root).report
    assert d["shape"]["n_test"] == rep.positive + rep.negative == d["jiang"]["n_test"]
    assert 0 <= d["jiang"]["accuracy_mean"] <= 1


@pytest.mark.parametrize("preset", ["lenz", "default"])
def test_features_raw_writes_unwhitened_blocks_masks_and_rects(synth_root, tmp_path, preset):
    """``features --raw``: X (N, 4032) before any whitening, channel blocks D, Y, U, V, Nx,
    Ny, Nz of 24x24 row-major, masks alike, the file's rectangles; equal to the library's
    raw features of the same rectangles."""
    from bnsae.config import feature_preset
    from bnsae.data.cornell import load_dataset
    from bnsae.features import raw_rectangle_features
    out = tmp_path / "f.npz"
    r = run("features", str(synth_root), "--raw", "--preset", preset, "--out", str(out),
            env={"BNSAE_HOME": str(tmp_path / "home")})
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["raw"] and info["preset"] == preset and info["remove_table_plane"] == (preset == "default")
    z = np.load(out)
    n = len(z["y"])
    assert z["X"].shape == (n, 4032) and z["masks"].shape == (n, 4032) and z["rects"].shape == (n, 4, 2)
    ds = load_dataset(synth_root)
    iid = int(z["image_ids"][0])
    sel = z["image_ids"] == iid
    rec = ds.record(iid)
    df = ds.rectangles()
    file_rects = ds.all_rects()[(df["image_id"] == iid).to_numpy()]
    np.testing.assert_array_equal(z["rects"][sel], file_rects.astype(np.float32))
    cfg = feature_preset(preset)
    raw = raw_rectangle_features(ds.load_rgb(rec), ds.load_depth(rec), file_rects, np.zeros(sel.sum(), int), cfg,
                                 device="cpu")
    # (the CLI batches 4 images per atlas: float32 sampling coordinates differ slightly, and the
    # normals, gradients over the grid, amplify that to ~1e-3)
    np.testing.assert_allclose(z["X"][sel].reshape(-1, 7, 24, 24), raw.x.numpy(), atol=3e-3)
    np.testing.assert_allclose(z["masks"][sel].reshape(-1, 7, 24, 24), raw.mask.numpy(), atol=1e-3)
    d = z["X"][sel][:, :576]
    assert np.abs(d).max() < 0.5          # metres, mean removed, not divided by the patch std


def test_detect_figures_with_spreads_thresholds_and_vis(synth_root, tmp_path):
    """detect: every figure with its spread over folds; --iou-threshold 0 / --angle-threshold 90
    accept at least what the defaults do; --vis draws every held-out image."""
    env = {"BNSAE_HOME": str(tmp_path / "home")}
    base = ("detect", "--train", str(synth_root), "--folds", "2", "--profile", "ci", "--detector", "paper", "--json")
    r = run(*base, env=env)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for k in ("top1", "topk", "oracle", "mean_best_iou"):
        assert f"{k}_std" in d and len(d[f"{k}_per_fold"]) == 2
        assert d[k] == pytest.approx(np.mean(d[f"{k}_per_fold"]), abs=1e-4)
        assert d[f"{k}_std"] == pytest.approx(np.std(d[f"{k}_per_fold"]), abs=1e-4)
    assert d["spread"] == "std over 2 folds" and 0 <= d["top1"] <= d["topk"] <= d["oracle"] <= 1
    vis = tmp_path / "vis"
    r = run(*base, "--iou-threshold", "0", "--angle-threshold", "90", "--n-grasps", "1", "--vis", str(vis), env=env)
    assert r.returncode == 0, r.stderr
    loose = json.loads(r.stdout)
    assert loose["images"] == d["images"] and loose["top1"] >= d["top1"] and loose["topk"] == loose["top1"]
    assert len(list(vis.glob("pcd*.grasps.png"))) == d["images"]
    r = run(*base[:-1], env=env)                                       # the text form: figure +- spread
    assert r.returncode == 0 and "top1: " in r.stdout and " +- " in r.stdout and "std over 2 folds" in r.stdout
    r = run("detect", "--train", str(synth_root), "--angle-threshold", "120")
    assert r.returncode == 2 and "--angle-threshold must be in [0, 90]" in r.stderr
    r = run("detect", "--train", str(synth_root), "--crop", "gt")
    assert r.returncode == 2 and "--crop applies to --method grconvnet or ggcnn, not to sae+bnsae" in r.stderr
