"""The synthetic twin against the real sample: generation time and the calibration table (docs/twin.md).

Generates an ``--images`` twin (paper profile's seed and backgrounds, no point clouds unless
``--pointclouds``) into a temporary folder, prints its generation time (and the 885-image time it
extrapolates to, beside the issue's 120 s target, as a ratio), then
``calibration.compare`` of the twin against the real sample (the cheap rows and chance / shape /
logistic regression; network rows with ``--networks sae+bnsae,...``). ``--folds`` adds, per
row, the range of the real value over the training images of the real sample's image-wise
5-fold split (``kfold_indices`` over image ids, the calibration seed) and on how many of those
training sets the twin's row is within tolerance: the targets the twin's settings were fitted to.

    PYTHONPATH=. .venv/bin/python benchmarks/twin.py --images 150 --folds
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from bnsae import config
from bnsae.data.cornell import load_dataset
from bnsae.data.default import real_sample_root
from bnsae.data.splits import kfold_indices
from bnsae.data.twin import write_synthetic_dataset
from bnsae.experiments import calibration

TARGET_S = 120.0          # the 885-image paper-profile twin in under 2 minutes on 2 cores


def fold_columns(table: pd.DataFrame, twin_root, real_root, prof) -> pd.DataFrame:
    """``table`` with, per row, the real value's range over the folds' training sets and the
    number of those sets the twin's row is within tolerance of (cheap rows only)."""
    cal = config.calibration(prof)
    twin = calibration.statistics(twin_root, prof, recognition=False)   # raw values (the table holds gaps)
    real = load_dataset(real_root)
    ids = np.array([r.image_id for r in real.records])
    per = []
    for tr, _ in kfold_indices(ids, cal.folds, cal.seed):
        fold = calibration.statistics(real.subset(ids[tr]), prof, recognition=False)
        per.append(calibration.compare(twin, fold).set_index("statistic"))
    key = table.statistic
    vals = np.array([p.real.reindex(key).to_numpy() for p in per])
    ok = np.array([p["pass"].reindex(key).fillna(False).to_numpy(dtype=bool) for p in per])
    has = np.isfinite(vals).all(axis=0)
    return table.assign(**{"folds real min": np.where(has, vals.min(axis=0), np.nan),
                           "folds real max": np.where(has, vals.max(axis=0), np.nan),
                           "folds pass": np.where(has, ok.sum(axis=0), -1)})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=150)
    ap.add_argument("--pointclouds", type=int, default=0)
    ap.add_argument("--networks", default="", help="comma-separated network variants for the recognition rows")
    ap.add_argument("--real", type=Path, default=None, help="the real root (default: bnsae's real sample)")
    ap.add_argument("--folds", action="store_true", help="also the real rows' range over the folds' training sets")
    args = ap.parse_args(argv)
    prof = config.profile("paper")
    real = args.real or real_sample_root()
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "twin"
        t = time.perf_counter()
        write_synthetic_dataset(out, images=args.images, seed=prof.synth.seed, pointclouds=args.pointclouds,
                                backgrounds=prof.synth.backgrounds, progress=False)
        s = time.perf_counter() - t
        per885 = s * 885 / args.images
        print(f"generation: {args.images} images in {s:.1f} s; 885 images ~ {per885:.0f} s "
              f"= {per885 / TARGET_S:.2f} x the {TARGET_S:.0f} s target")
        if real is None:
            print("no real sample found: calibration table skipped")
            return
        nets = tuple(n for n in args.networks.split(",") if n)
        table = calibration.calibration_table(out, real, prof, networks=nets)
        if args.folds:
            table = fold_columns(table, out, real, prof)
    with pd.option_context("display.width", 200, "display.max_rows", 200):
        print(table.to_string(index=False))
    print(f"{int(table['pass'].sum())} of {len(table)} rows within tolerance")
    if args.folds:
        print("folds pass: training sets of the real sample's folds the row is within tolerance of (-1: not measured)")


if __name__ == "__main__":
    main()
