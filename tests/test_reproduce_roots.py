"""`reproduce --profile ci` end to end on the roots users have: tiff-only (the real sample, as most
public copies ship), clouds-only; killed with SIGKILL during notebook 02 and run again, it finishes
with the same deterministic tables as an uninterrupted run.

The roots are small (eight images) so that three full runs fit the CI budget: a run's cost is
mostly nine kernel starts and the CI-profile training, not the images.
"""
from __future__ import annotations

import os
import re
import signal
from pathlib import Path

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


def _deterministic(out: Path) -> dict:
    """The tables whose every byte follows from data, seed and code (timings dropped)."""
    keep = {}
    for t in ("table1_recognition", "table2_iou", "table4_iou", "mask_threshold_curve", "fig3_mask_stats"):
        keep[t] = (out / "tables" / f"{t}.csv").read_bytes()
    t3 = pd.read_csv(out / "tables" / "table3_ablation.csv")
    keep["table3_ablation"] = t3.drop(columns=[c for c in t3 if "seconds" in c]).to_csv(index=False).encode()
    return keep


@pytest.fixture(scope="module")
def tiff_only(real_root, tmp_path_factory):
    """The uninterrupted run on a tiff-only subset of the real sample."""
    tmp = tmp_path_factory.mktemp("tiff-only")
    root = _subset(real_root, tmp / "cornell")
    p = _reproduce(root, tmp / "out", tmp / "home", tmp / "log")
    assert _finish(p) == 0, (tmp / "log").read_text()[-3000:]
    return root, tmp / "out"


@pytest.mark.real_data
def test_reproduce_on_a_tiff_only_root(tiff_only):
    root, out = tiff_only
    assert not list(root.rglob("pcd????.txt"))
    report = _assert_full_report(out)
    t1 = pd.read_csv(out / "tables" / "table1_recognition.csv").set_index("method")
    assert t1.loc["jiang+fpfh", "note"].startswith("not available: no point clouds")
    assert pd.isna(t1.loc["jiang+fpfh", "accuracy_%"]) and t1.loc["sae+bnsae", "accuracy_%"] > 0
    assert "Not checked on this data: jiang+fpfh (not available: no point clouds" in report


@pytest.mark.real_data
def test_reproduce_killed_during_notebook_02_and_rerun(tiff_only, tmp_path):
    root, reference = tiff_only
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
    _assert_full_report(out)
    assert _deterministic(out) == _deterministic(reference)


def test_reproduce_on_a_clouds_only_root(tmp_path):
    from bnsae.data.synth import write_synthetic_dataset
    root = write_synthetic_dataset(tmp_path / "clouds", images=N_IMAGES, seed=11, pointclouds=N_IMAGES,
                                   backgrounds=3, progress=False)
    for p in root.rglob("pcd*d.tiff"):
        p.unlink()
    p = _reproduce(root, tmp_path / "out", tmp_path / "home", tmp_path / "log")
    assert _finish(p) == 0, (tmp_path / "log").read_text()[-3000:]
    _assert_full_report(tmp_path / "out")
    t1 = pd.read_csv(tmp_path / "out" / "tables" / "table1_recognition.csv").set_index("method")
    assert t1.loc["jiang+fpfh", "accuracy_%"] > 0 and pd.isna(t1.loc["jiang+fpfh", "note"])


@pytest.mark.real_data
def test_fpfh_without_point_clouds_is_not_available(real_root):
    from bnsae.experiments.recognition import evaluate_methods
    res = evaluate_methods(real_root, ["shape", "jiang+fpfh"], seeds=1, profile="ci", progress=False)
    assert res["jiang+fpfh"] == {"not_available": "no point clouds (pcdNNNN.txt) in this root; FPFH needs them"}
    assert 0.5 < res["shape"]["accuracy_mean"] <= 1
