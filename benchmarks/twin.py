"""The synthetic twin against the real sample: generation time and the calibration table (docs/twin.md).

Generates an ``--images`` twin (paper profile's seed and backgrounds, no point clouds unless
``--pointclouds``) into a temporary folder, prints its generation time (and the 885-image time it
extrapolates to, beside the issue's 120 s target, as a ratio), then
``calibration.compare`` of the twin against the real sample (the cheap rows and chance / shape /
logistic regression; network rows with ``--networks sae+bnsae,...``).

    PYTHONPATH=. .venv/bin/python benchmarks/twin.py --images 150
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import pandas as pd

from bnsae import config
from bnsae.data.default import real_sample_root
from bnsae.data.synth import write_synthetic_dataset
from bnsae.experiments import calibration

TARGET_S = 120.0          # issue 12: the 885-image paper-profile twin in under 2 minutes


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=150)
    ap.add_argument("--pointclouds", type=int, default=0)
    ap.add_argument("--networks", default="", help="comma-separated network variants for the recognition rows")
    ap.add_argument("--real", type=Path, default=None, help="the real root (default: bnsae's real sample)")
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
    with pd.option_context("display.width", 200, "display.max_rows", 200):
        print(table.to_string(index=False))
    print(f"{int(table['pass'].sum())} of {len(table)} rows within tolerance")


if __name__ == "__main__":
    main()
