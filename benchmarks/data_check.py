"""`data check` speed: the full check (every file opened) and `--quick` on a synthetic Cornell set.

Target (issue 9): on the 885-image synthetic set, the full check under 30 s and
``--quick`` under 3 s on a 2-core machine. The set is written once under
``--root`` if missing (``data synth``; about a minute and 1.5 GB). Each check
runs as a user runs it, ``python -m bnsae --quiet data check ROOT``, so the
times include the interpreter's start.

    python benchmarks/data_check.py [--root data/synthetic-885-check] [--images 885] [--repeat 1]

The last line is one JSON object: images, files, full_seconds, quick_seconds.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _timed(args, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "bnsae", "--quiet", *args], capture_output=True, text=True)
        best = min(best, time.perf_counter() - t0)
        if r.returncode != 0:
            raise SystemExit(f"data check failed: {r.stderr.strip()}")
    return best


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(REPO / "data" / "synthetic-885-check"))
    ap.add_argument("--images", type=int, default=885)
    ap.add_argument("--repeat", type=int, default=1)
    a = ap.parse_args(argv)
    root = Path(a.root)
    if not root.exists():
        from bnsae.data.twin import write_synthetic_dataset
        write_synthetic_dataset(root, images=a.images, seed=0, pointclouds=10)
    files = sum(1 for p in root.rglob("pcd*") if p.suffix in (".png", ".tiff", ".txt"))
    full = _timed(["data", "check", str(root), "--json"], a.repeat)
    quick = _timed(["data", "check", str(root), "--quick", "--json"], a.repeat)
    print(f"{root}: {files} files; full check {full:.1f} s, --quick {quick:.2f} s")
    res = {"images": a.images, "files": files, "full_seconds": round(full, 2), "quick_seconds": round(quick, 2)}
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
