"""`reproduce --profile ci` end to end on the roots users have: tiff-only (the real sample's layout,
as most public copies ship), killed with SIGKILL during notebook 02 and run again; clouds-only.

The roots are small (eight images): a run's cost is mostly nine kernel starts and the CI-profile
training, not the images, and two runs must fit the CI budget.
"""
from __future__ import annotations

import os
import re
import signal
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from procs import finish as _finish, kill as _kill, start as _start, wait_for as _wait_for

N_IMAGES = 8
# what REPORT.md prints for a table, figure or verdict whose inputs are missing
MISSING = re.compile(r"was not produced in this run|was not computed|no figure `")
TABLES = ("table1_recognition", "table3_ablation", "table2_iou", "table4_iou", "detection_accuracy",
          "fig3_mask_stats", "mask_threshold_curve")


def _subset(real_root: Path, dst: Path, n: int = N_IMAGES) -> Path:
    """The first ``n`` images of the real sample (links, not copies), its backgrounds and z.txt."""
    (dst / "01").mkdir(parents=True)
    ids = sorted({p.name[3:7] for p in (real_root / "01").glob("pcd*r.png")})[:n]
    for i in ids:
        for p in (real_root / "01").glob(f"pcd{i}*"):
            (dst / "01" / p.name).symlink_to(p)
    (dst / "backgrounds").symlink_to(real_root / "backgrounds")
    (dst / "z.txt").symlink_to(real_root / "z.txt")
    return dst


def _reproduce(root, out, home, log):
    return _start(["reproduce", "--profile", "ci", "--data", str(root), "--out", str(out)], home, log)


def _assert_full_report(out: Path):
    report = (out / "REPORT.md").read_text()
    assert not MISSING.search(report), MISSING.search(report)
    for t in TABLES:
        assert (out / "tables" / f"{t}.csv").exists(), t
    steps = [s.split(" |")[0] for s in re.findall(r"^\| (\d\d_\w+) \|", report, re.M)]
    assert len(steps) == 9, steps
    return report


@pytest.mark.real_data
def test_reproduce_on_a_tiff_only_root_killed_and_rerun(real_root, tmp_path, monkeypatch):
    """As a new user: the real sample's layout (tiffs, no clouds); SIGKILL during notebook 02,
    Ctrl-C during 03, run again: a full report; the features it resumed from are byte for byte
    those of an uninterrupted computation (everything after them is deterministic under the seed)."""
    root = _subset(real_root, tmp_path / "cornell")
    assert not list(root.rglob("pcd????.txt"))
    out, home, log = tmp_path / "out", tmp_path / "home", tmp_path / "log"
    p = _reproduce(root, out, home, log)
    _wait_for(p, lambda: "[2/9] 02_features ..." in log.read_text(errors="replace"), timeout=600)
    assert _kill(p) == -signal.SIGKILL
    assert not (out / "REPORT.md").exists()
    p = _reproduce(root, out, home, log)                  # then Ctrl-C during the training notebook
    _wait_for(p, lambda: "[3/9] 03_sae_pretraining ..." in log.read_text(errors="replace"), timeout=600)
    os.kill(p.pid, signal.SIGINT)
    assert _finish(p, 120) == 130
    text = log.read_text(errors="replace")
    assert "Traceback" not in text and text.count("interrupted; run the same command again") == 1, text[-2000:]
    p = _reproduce(root, out, home, log)
    assert _finish(p) == 0, log.read_text()[-3000:]
    report = _assert_full_report(out)
    t1 = pd.read_csv(out / "tables" / "table1_recognition.csv").set_index("method")
    assert t1.loc["jiang+fpfh", "note"].startswith("not available: no point clouds")
    assert pd.isna(t1.loc["jiang+fpfh", "accuracy_%"]) and t1.loc["sae+bnsae", "accuracy_%"] > 0
    assert "Not checked on this data: jiang+fpfh (not available: no point clouds" in report

    from bnsae import config, features
    from bnsae.data.cornell import load_dataset
    cfg = config.profile("ci").features
    fresh = features.dataset_features(load_dataset(root), cfg, cache=False, progress=False)
    monkeypatch.setenv("BNSAE_HOME", str(home))
    monkeypatch.setattr(features, "_compute_dataset", lambda *a, **k: pytest.fail("not in the run's cache"))
    used = features.dataset_features(load_dataset(root), cfg, progress=False)
    for name in ("x", "mask", "y", "image_ids", "rect_index", "rects"):
        a, b = np.asarray(getattr(used, name)), np.asarray(getattr(fresh, name))
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name


def test_reproduce_on_a_clouds_only_root_without_backgrounds(tmp_path):
    import shutil

    from bnsae.data.twin import write_synthetic_dataset
    root = write_synthetic_dataset(tmp_path / "clouds", images=N_IMAGES, seed=11, pointclouds=N_IMAGES,
                                   backgrounds=3, progress=False)
    for p in root.rglob("pcd*d.tiff"):
        p.unlink()
    shutil.rmtree(root / "backgrounds")            # detection then finds the object from depth alone
    p = _reproduce(root, tmp_path / "out", tmp_path / "home", tmp_path / "log")
    assert _finish(p) == 0, (tmp_path / "log").read_text()[-3000:]
    _assert_full_report(tmp_path / "out")
    t1 = pd.read_csv(tmp_path / "out" / "tables" / "table1_recognition.csv").set_index("method")
    assert t1.loc["jiang+fpfh", "accuracy_%"] > 0 and pd.isna(t1.loc["jiang+fpfh", "note"])
    from bnsae.data.cornell import load_dataset
    rep = load_dataset(root).report
    assert rep.point_clouds == rep.images == N_IMAGES and rep.backgrounds == 0


@pytest.mark.real_data
def test_fpfh_without_point_clouds_is_not_available(real_root):
    from bnsae.experiments.recognition import evaluate_methods
    res = evaluate_methods(real_root, ["shape", "jiang+fpfh"], seeds=1, profile="ci", progress=False)
    assert res["jiang+fpfh"] == {"not_available": "no point clouds (pcdNNNN.txt) in this root; FPFH needs them"}
    assert 0.5 < res["shape"]["accuracy_mean"] <= 1
