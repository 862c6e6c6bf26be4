"""BN-SAE against GR-ConvNet and GG-CNN on the real sample (issue 42; bnsae.modern.compare).

Runs a plan of steps, each ``METHOD/CROP/FOLDS[/N]``:

* ``METHOD``: ``grconvnet``, ``ggcnn`` or a BN-SAE variant (``sae+bnsae``, ``sae-reg``);
* ``CROP``: the modern networks' crop protocol, ``object`` (background subtraction, no
  ground truth at test time: the headline) or ``gt`` (the release's crop on the ground
  truth); ``search`` for BN-SAE (Lenz's search in its object mask);
* ``FOLDS``: ``all`` or the fold ids to run joined by ``+`` (``0+1``) of the ``--folds``
  ``--split``-wise folds; a fold gives the same result alone as inside the full run;
* ``N``: train each fold on N of its training images (the learning curve; the same subset
  for every method), default all;
* ``@EPOCHS``: a network trained for that many epochs instead of the budget's, fewer or more
  (the same batches an epoch): the budget check, which says whether a longer training changes the row
  (``bnsae.modern.compare.budget_check``). Such a row is kept out of the table and the curve.

Each step prints top-1, top-5 and the ceiling (mean ± std over folds), seconds per image and,
for the networks, the training's seconds, crops and the validation curve. The float32 matmul
peak (``bnsae.timing.matmul_peak_gflops``) is measured before and after every step, so that
each step's seconds have the peak of the same run beside them. Results go to ``--out``
(default ``benchmarks/modern.json``), merged by step with what the file holds, each step with
the command line that produced it. A step's seconds per image are those of the run that computed
its folds (cached); ``--speed-images`` then times every method alternately on the same held-out
images in this run, beside the matmul peak measured around it (``speed`` in the JSON): the speed
comparison. Every result is cached (bnsae.cache): a rerun takes seconds.

    .venv/bin/python benchmarks/modern.py                                   # the default plan
    .venv/bin/python benchmarks/modern.py --steps ggcnn/object/all,grconvnet/object/0+1
    .venv/bin/python benchmarks/modern.py --steps grconvnet/object/0+1/15,sae+bnsae/search/0+1/15
    .venv/bin/python benchmarks/modern.py --steps "" --speed-images 8               # the speed run alone
    .venv/bin/python benchmarks/modern.py --steps grconvnet/object/all@30 --speed-images 0   # the budget check

Paper profile by default (``--profile``), at the full training budget
(``bnsae.modern.settings``). On the 2-core development machine a fold's training took 7 to 15
minutes for either network on one thread (``OMP_NUM_THREADS=1``, two or three plans run side by
side): five folds of one network under one crop take about an hour; a BN-SAE row (five mined
evaluators and the search of 61 images) 7-9 minutes. A training's result depends at float32
rounding on its thread count, which the cache key does not hold: run every row on the same count
(one thread here). Each row stores its seconds, its threads and the matmul peak.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import torch

from bnsae import config
from bnsae.cache import atomic_write_text
from bnsae.data.cornell import load_dataset
from bnsae.data.default import real_sample_root
from bnsae.modern.compare import comparison_table, is_modern, method_detection, speed
from bnsae.modern.settings import modern_config
from bnsae.timing import matmul_peak_gflops

DEFAULT_STEPS = ("ggcnn/object/all,grconvnet/object/all,sae+bnsae/search/all,sae-reg/search/all,"
                 "ggcnn/gt/all,grconvnet/gt/all,"
                 "grconvnet/object/all/15,sae+bnsae/search/all/15,grconvnet/object/all/30,sae+bnsae/search/all/30")


def parse_step(step: str) -> dict:
    body, at, epochs = step.strip().partition("@")
    parts = body.split("/")
    if len(parts) not in (3, 4):
        raise SystemExit(f"step {step!r}: expected METHOD/CROP/FOLDS[/N][@EPOCHS]")
    method, crop, folds = parts[:3]
    if is_modern(method) == (crop == "search"):
        raise SystemExit(f"step {step!r}: crop 'search' is BN-SAE's; the networks take 'object' or 'gt'")
    if at and not (is_modern(method) and epochs.isdigit() and int(epochs) > 0):
        raise SystemExit(f"step {step!r}: @EPOCHS takes a positive whole number of epochs, for a network only")
    fold_ids = None if folds == "all" else [int(f) for f in folds.split("+")]
    return {"step": step.strip(), "method": method, "crop": "object" if crop == "search" else crop,
            "fold_ids": fold_ids, "train_images": int(parts[3]) if len(parts) == 4 else None,
            "epochs": int(epochs) if at else None}


def run_step(ds, s: dict, args) -> dict:
    peak0 = matmul_peak_gflops()
    t = time.perf_counter()
    cfg = None if s["epochs"] is None else modern_config(args.profile).with_epochs(s["method"], s["epochs"])
    r = method_detection(ds, s["method"], s["crop"], args.folds, args.split, args.profile, args.seed,
                         s["train_images"], progress=True, fold_ids=s["fold_ids"], cfg=cfg)
    wall = time.perf_counter() - t
    peak = {"before": round(peak0, 1), "after": round(matmul_peak_gflops(), 1)}
    return {**r, "step": s["step"], "epochs_asked": s["epochs"], "wall_seconds": round(wall, 1),
            "matmul_peak_gflops": peak, "command": shlex.join(["benchmarks/modern.py"] + sys.argv[1:]),
            "threads": torch.get_num_threads(), "device": str(config.device())}


def print_row(r: dict) -> None:
    line = (f"{r['step']}: top-1 {100 * r['accuracy_mean']:.1f} ± {100 * r['accuracy_std']:.1f}%, "
            f"top-5 {100 * r['top5_mean']:.1f} ± {100 * r['top5_std']:.1f}%, "
            f"ceiling {100 * r['oracle_mean']:.1f} ± {100 * r['oracle_std']:.1f}% over folds {r['fold_ids']} "
            f"of {r['of_folds']} ({r['images']} images, {r['trained_images_per_fold']:.1f} trained on a fold); "
            f"{r['seconds_per_image']:.3f} s/image at a matmul peak of {r['matmul_peak_gflops']['before']} GFLOP/s; "
            f"wall {r['wall_seconds']} s")
    print(line, flush=True)
    for f, curve in zip(r["fold_ids"], r.get("val_curve") or []):
        print(f"  fold {f} validation loss by epoch: " + ", ".join(f"{h['val_loss']:.4f}" for h in curve)
              + f" (train {r['train_seconds'][r['fold_ids'].index(f)]:.0f} s)")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=None, help="Cornell root (default: the real sample beside the checkout)")
    ap.add_argument("--steps", default=DEFAULT_STEPS)
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--split", default="object", choices=("object", "image"))
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(Path(__file__).with_name("modern.json")))
    ap.add_argument("--speed-images", type=int, default=8,
                    help="time every method on this many held-out images of fold 0 in one run (0: skip)")
    ap.add_argument("--speed-methods", default="grconvnet,ggcnn,sae+bnsae,sae-reg")
    args = ap.parse_args(argv)
    root = args.root or real_sample_root()
    if root is None:
        raise SystemExit("no real Cornell sample at hand: pass --root")
    ds = load_dataset(root)
    out = Path(args.out)
    stored = json.loads(out.read_text()) if out.exists() else {"rows": {}}
    stored.update({"root": str(root), "split": args.split, "folds": args.folds, "profile": args.profile,
                   "seed": args.seed})
    for step in filter(None, (x.strip() for x in args.steps.split(","))):     # --steps "": the speed run only
        s = parse_step(step)
        r = run_step(ds, s, args)
        key = f"{args.split}/{args.folds}/{s['step']}"
        stored["rows"][key] = r
        atomic_write_text(out, json.dumps(stored, indent=1, default=str))
        print_row(r)
    if args.speed_images:
        if not stored["rows"]:
            raise SystemExit(f"{out}: no stored row to take fold 0's held-out images from; run a step first")
        ids = sorted(r["image_id"] for r in next(iter(stored["rows"].values()))["per_image"] if r["fold"] == 0)
        sp = speed(ds, args.speed_methods.split(","), ids[:args.speed_images], args.profile, args.seed, args.folds,
                   args.split)
        stored["speed"] = {**sp, "command": shlex.join(["benchmarks/modern.py"] + sys.argv[1:])}
        atomic_write_text(out, json.dumps(stored, indent=1, default=str))
        peak = sp["matmul_peak_gflops"]
        print(f"seconds per image in one run ({sp['images']} images, fastest of {sp['repeats']}, median), matmul peak "
              f"{peak['start']:.0f} -> {peak['end']:.0f} GFLOP/s: "
              + ", ".join(f"{m} {v:.3f} s" for m, v in sp["seconds_per_image"].items()))
    rows = [r for r in stored["rows"].values()
            if r["split"] == args.split and r["train_images_asked"] is None and not r.get("epochs_asked")]
    print(comparison_table(rows).to_string(index=False))


if __name__ == "__main__":
    main()
