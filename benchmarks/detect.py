"""Detection speed: Lenz's one-pass search and the two-pass cascade on real Cornell images.

For real 640x480 images of the shared Cornell sample (object region from the
background image named in z.txt) and the paper's search (SearchConfig
defaults: 12 angles, 45 window sizes, 10 px stride), prints per image the
number of candidates and the seconds spent, then the median seconds per image
and candidates per second for

* the one-pass search: every candidate scored by a 200-200 SAE+BN-SAE network
  (Lenz features + network, eq. 3 argmax);
* the cascade: a 50-50 network scores every candidate, the 200-200 network
  rescores the top ``cascade_keep`` (Lenz's two-pass system).

Networks are randomly initialised unless trained ones are at hand: the speed
does not depend on the weights. The whitener is fitted on the sample's own
rectangles (only its statistics' shape matters for speed). Lenz et al.'s
two-pass system needed about 13.5 s per image (recalled).

Then (unless ``--no-mining``) the evaluator trained for the search
(``bnsae.mining``, paper profile, sae+bnsae) is trained from an empty cache on
the sample's images of every fold but the first (image-wise 5-fold), and the
seconds of each part are printed: search labels, feature extraction and
Algorithm 1 per round. Speed ratios measured in the same run: the network's
GFLOP/s while scoring candidates against the measured float32 matmul peak (the first layer's
multiply-adds counted on each window's crop block, the inputs the search multiplies:
``bnsae.detection.window_blocks``).

    python benchmarks/detect.py [--images 5] [--repeats 3] [--root ../shared/cornell] [--threads N] [--no-mining]
                                [--compare-with ROOT]

Each image is searched ``--repeats`` times and its fastest run is kept (the ``timeit``
convention: on a shared machine the minimum is the run least disturbed by other load);
the median over images is reported.

``--compare-with ROOT`` also searches each image with the checkout at ``ROOT`` (e.g. the code before
a change; benchmarks/versions.py), the same network and whitener handed over through their state,
alternately with this one, ``--repeats`` times each, and reports the ratio of the medians over images
of each image's fastest one-pass search and the geometric mean of the per-image ratios (other / this:
above 1, this checkout is faster), and whether both picked the same rectangle on every image.

The matmul peak is measured before and after the searches (the best of ``--repeats``), and
the per-image seconds are normalised to a 344 GFLOP/s peak: ``seconds x peak / 344``.

The last line is one JSON object: candidates, seconds_per_image,
candidates_per_s, cascade_seconds_per_image, matmul_peak_gflops,
scoring_gflops, normalised_seconds_per_image, and with mining mining_seconds (total), mining_train_seconds
(per round), mining_search_seconds (per round), mining_rows.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bnsae.timing import REFERENCE_PEAK_GFLOPS, at_reference, matmul_peak_gflops  # noqa: E402


def matmul_peak(dev, repeats: int = 3) -> float:
    """The float32 matmul peak (GFLOP/s, :func:`bnsae.timing.matmul_peak_gflops`), the best of
    ``repeats`` measurements (the fastest, as for the searches)."""
    return max(matmul_peak_gflops(seconds=0.5, device=dev) for _ in range(max(repeats, 1)))


def compare_versions(root, ds, recs, whitener, model, prof, dev, repeats: int) -> dict:
    """The one-pass search of this checkout against the one at ``root`` (module doc)."""
    import dataclasses

    from bnsae.detection import Evaluator, detect
    from bnsae.models import model_payload
    from versions import alternate, load_other, ratio_interval

    o = load_other(root, "config", "detection", "features", "models")
    print(f"comparing with {o.root}")
    ocfg = o.config.SearchConfig(**dataclasses.asdict(prof.search))
    ofeat = o.config.FeatureConfig(**dataclasses.asdict(prof.features))
    omodel = o.models.model_from_payload(model_payload(model)).to(dev).eval()
    ev_this = Evaluator(whitener, model, prof.features, device=dev, batch=prof.search.batch)
    ev_other = o.detection.Evaluator(o.features.FeatureWhitener.from_state_dict(whitener.state_dict()), omodel, ofeat,
                                     device=dev, batch=prof.search.batch)
    this_s, other_s, same = [], [], True
    for rec in recs:
        rgb, depth, bg = ds.load_rgb(rec), ds.load_depth(rec), ds.load_background(rec)
        got = {}

        def run(lib, ev, cfg, tag):
            def call():
                got[tag] = lib.detect(rgb, depth, ev, cfg, background=bg)
            return call
        r = alternate(run(sys.modules["bnsae.detection"], ev_this, prof.search, "this"),
                      run(o.detection, ev_other, ocfg, "other"), repeats, warmup=False)
        this_s.append(min(r["this_seconds"]))
        other_s.append(min(r["other_seconds"]))
        same &= bool(np.allclose(got["this"].top, got["other"].top, atol=1e-6))
        print(f"pcd{rec.image_id:04d}: one-pass {other_s[-1]:.3f} s (other) vs {this_s[-1]:.3f} s (this)")
    ratio = float(np.median(other_s) / np.median(this_s))
    geo, lo, hi = ratio_interval(this_s, other_s)
    print(f"median one-pass {np.median(other_s):.3f} s (other) vs {np.median(this_s):.3f} s (this): ratio "
          f"{ratio:.3f}, geometric mean of the per-image ratios {geo:.3f} [{lo:.3f}, {hi:.3f}] (fastest of "
          f"{repeats} alternating runs per image; 95% bootstrap over images); same best rectangle on every image: {same}")
    return {"ratio_other_over_this": round(ratio, 3), "geomean_ratio": round(geo, 3),
            "geomean_interval": [round(lo, 3), round(hi, 3)],
            "this_seconds_per_image": round(float(np.median(this_s)), 3),
            "other_seconds_per_image": round(float(np.median(other_s)), 3), "same_best": same}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(REPO.parent / "shared" / "cornell"))
    ap.add_argument("--images", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3, help="searches per image; the fastest is kept")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--no-mining", action="store_true", help="skip timing the search-trained evaluator")
    ap.add_argument("--compare-with", metavar="ROOT", help="another checkout, timed alternately with this one")
    args = ap.parse_args(argv)

    import torch
    if args.threads:
        torch.set_num_threads(args.threads)
    os.environ.setdefault("BNSAE_HOME", str(Path("/tmp") / "bnsae-bench-home"))
    from bnsae import config
    from bnsae.data.cornell import load_dataset
    from bnsae.detection import Evaluator, detect, detect_cascade, window_blocks
    from bnsae.features import dataset_features, prepare_inputs
    from bnsae.models import build_model

    prof = config.profile("paper")
    cfg = prof.search
    dev = config.device()
    ds = load_dataset(args.root)
    recs = [r for r in ds.records if r.background_path is not None and r.has_depth]
    step = max(len(recs) // args.images, 1)
    recs = recs[::step][:args.images]

    fs = dataset_features(ds.subset([r.image_id for r in ds.records[:20]]), prof.features, device=dev,
                          cache=False, progress=False)
    whitener = prepare_inputs(fs, None, prof.features)[4]
    gen = torch.Generator().manual_seed(0)
    full = build_model("sae+bnsae", hidden=(200, 200), prof=prof, generator=gen).to(dev).eval()
    small = build_model("sae+bnsae", hidden=(cfg.cascade_hidden, cfg.cascade_hidden), prof=prof,
                        generator=gen).to(dev).eval()
    ev_full = Evaluator(whitener, full, prof.features, device=dev, batch=cfg.batch)
    ev_small = Evaluator(whitener, small, prof.features, device=dev, batch=cfg.batch)

    print(f"device {dev}, torch threads {torch.get_num_threads()}, {len(recs)} images, paper search "
          f"({len(cfg.angles_deg)} angles, {sum(w >= h for h in cfg.heights for w in cfg.widths)} sizes, "
          f"stride {cfg.stride}), random weights (speed does not depend on them)")
    peak_before = matmul_peak(dev, args.repeats)
    # warm-up (first-call allocations)
    r0 = recs[0]
    detect(ds.load_rgb(r0), ds.load_depth(r0), ev_full, cfg, background=ds.load_background(r0))

    one, cas, ncand, stages, inputs = [], [], [], [], []
    for rec in recs:
        rgb, depth, bg = ds.load_rgb(rec), ds.load_depth(rec), ds.load_background(rec)
        best, best_c = float("inf"), float("inf")
        for _ in range(max(args.repeats, 1)):
            t = time.perf_counter()
            d = detect(rgb, depth, ev_full, cfg, background=bg)
            s = time.perf_counter() - t
            if s < best:
                best, det = s, d
            t = time.perf_counter()
            d = detect_cascade(rgb, depth, ev_small, ev_full, cfg, background=bg)
            s = time.perf_counter() - t
            if s < best_c:
                best_c, det_c = s, d
        one.append(best)
        cas.append(best_c)
        ncand.append(det.n_candidates)
        stages.append(det.seconds)
        blocks = window_blocks(det.rects, prof.features)             # the first layer's columns per window
        inputs.append(float((7 * (blocks[:, 1] - blocks[:, 0]) * (blocks[:, 3] - blocks[:, 2])).sum()))
        print(f"pcd{rec.image_id:04d} {rec.object_name:>18}: {det.n_candidates:6d} candidates, one-pass "
              f"{one[-1]:6.2f} s (mask {det.seconds['mask']:.3f}, candidates {det.seconds['candidates']:.3f}, "
              f"scoring {det.seconds['score']:.2f}, rerank {det.seconds.get('rerank', 0.0):.2f}), cascade {cas[-1]:6.2f} s "
              f"(small {det_c.seconds['score_small']:.2f}, full {det_c.seconds['score_full']:.2f})")
    med = float(np.median(one))
    out = {"candidates": int(np.median(ncand)), "seconds_per_image": round(med, 3),
           "candidates_per_s": round(float(np.median(np.array(ncand) / np.array(one))), 1),
           "cascade_seconds_per_image": round(float(np.median(cas)), 3)}
    search_s = float(np.median([s["mask"] + s["candidates"] for s in stages]))
    print(f"median: {out['candidates']} candidates, one-pass {med:.2f} s/image "
          f"(of which region + candidate generation {search_s:.3f} s), cascade "
          f"{out['cascade_seconds_per_image']:.2f} s/image; Lenz's two-pass system ~13.5 s/image (recalled)")
    # speed ratio in this run: network FLOPs while scoring vs the measured matmul peak
    peak = max(peak_before, matmul_peak(dev, args.repeats))
    # the network's multiply-adds: layer 1 on each window's crop block (bnsae.detection.window_blocks), layers 2-3
    flops = [2 * (k * 200 + c * (200 * 200 + 200 * 2)) for k, c in zip(inputs, ncand)]
    scoring = [f / s["score"] for f, s in zip(flops, stages) if s["score"] > 0]
    out["matmul_peak_gflops"] = round(peak, 1)
    out["scoring_gflops"] = round(float(np.median(scoring)) / 1e9, 2)
    out["normalised_seconds_per_image"] = round(at_reference(med, peak), 4)
    mid = int(np.argsort(ncand)[len(ncand) // 2])                     # the median image
    floor = inputs[mid] * 2 * 200 / (REFERENCE_PEAK_GFLOPS * 1e9)
    dense = ncand[mid] * 2 * 4032 * 200 / (REFERENCE_PEAK_GFLOPS * 1e9)
    print(f"matmul peak {peak:.1f} GFLOP/s; network while scoring {out['scoring_gflops']:.2f} GFLOP/s "
          f"({out['scoring_gflops'] / peak:.1%} of peak)")
    print(f"one-pass {med:.3f} s/image here = {out['normalised_seconds_per_image']:.3f} s normalised to a "
          f"{REFERENCE_PEAK_GFLOPS:g} GFLOP/s matmul peak (x {peak:.1f} / {REFERENCE_PEAK_GFLOPS:g}); the first "
          f"layer's products alone on the median image's windows (their crop blocks' {inputs[mid] / ncand[mid]:.0f} "
          f"of 4032 inputs a window on average) take {floor:.3f} s at that peak ({dense:.3f} s on all 4032)")

    if args.compare_with:
        out["compare"] = compare_versions(args.compare_with, ds, recs, whitener, full, prof, dev, args.repeats)

    if not args.no_mining:
        import tempfile
        from bnsae.data.splits import kfold_indices
        from bnsae.mining import train_search_evaluator
        os.environ["BNSAE_HOME"] = tempfile.mkdtemp(prefix="bnsae-bench-mining-")   # empty cache
        ids = np.array(sorted(r.image_id for r in ds.records if r.has_depth and len(r.pos)))
        test = next(iter(kfold_indices(ids, 5, 0)))[1]
        train_ids = np.setdiff1d(ids, ids[test])
        t = time.perf_counter()
        _, st = train_search_evaluator(ds, train_ids, "sae+bnsae", prof, seed=0, device=dev)
        total = time.perf_counter() - t
        out.update(mining_seconds=round(total, 1), mining_train_seconds=[round(v, 1) for v in st["train_seconds"]],
                   mining_search_seconds=[round(v, 1) for v in st["mining_seconds"]], mining_rows=st["rows"])
        print(f"search-trained evaluator on {len(train_ids)} training images: {total:.1f} s in all; "
              f"Algorithm 1 per round {out['mining_train_seconds']} s, search labels / mining per round "
              f"{out['mining_search_seconds']} s; rows {st['rows']}")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
