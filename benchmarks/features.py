"""Benchmark of the batched Lenz feature extractor (bnsae.features, docs/method.md s.3 steps 1-9).

Measures, in one run and on the same inputs:

* rectangles per second of :func:`bnsae.features.raw_rectangle_features`
  (full steps 1-6 on real Cornell images, ~5000 random Cornell-sized
  rectangles per batch of 4 images, warm-up excluded);
* rectangles per second of the dense per-image path, steps 1-9 on one image:
  :func:`bnsae.features.image_rectangle_features` (the whole 24x24 crop of every rectangle, as
  :meth:`bnsae.detection.Evaluator.margin` scores given rectangles) and
  :func:`bnsae.features.image_symmetric_inputs` (the rerank's 4 views per rectangle); the search's
  own scoring (:func:`bnsae.detection.window_margins`, on the crop blocks) is timed by
  ``benchmarks/detect.py``;
* rectangles per second of a straightforward per-rectangle reference
  (``cv2.warpAffine`` crop at native resolution, the same outlier removal,
  nearest hole filling, ``np.gradient`` normals and YUV in numpy, then
  ``cv2.resize`` INTER_AREA/INTER_CUBIC keeping the aspect ratio), and how
  closely the two agree (correlation per channel);
* (a) writing the synthetic paper-profile set (885 images) with
  ``bnsae.data.twin.write_synthetic_dataset`` (or reusing one: ``--synth-root``) and
  (b) :func:`bnsae.features.dataset_features` on it: the first call (computed) and the
  cached load time (second call).

``--table-plane`` also measures the effect of ``remove_table_plane`` on the real
sample: logistic regression on the whitened features, 5-fold image-wise CV.

Last line: one JSON object (keys rects_per_s, detection_rects_per_s, symmetric_rects_per_s,
reference_rects_per_s, speedup, synth_seconds, features_seconds, cached_load_seconds; null where
a part could not run; load_avg_start and load_avg_end, the 1-minute load average around the run:
with other jobs on the cores the rates drop, the batched extractor's more than the
single-threaded reference's).

``--compare-with ROOT`` times another checkout's extractor (e.g. ``git worktree add /tmp/before
HEAD~1``) in the same process, call by call alternately with this one, and adds
``ratio_other_over_this`` (median seconds per call, other / this: above 1, this checkout is faster):
on a shared machine the load drifts between separate runs, so that is the ratio to trust.

Threads: ``--threads N`` sets ``torch.set_num_threads(N)``; the extractor uses that
many chunk worker threads, each single-threaded (see ``bnsae.features.extract._run_chunks``).

    .venv/bin/python benchmarks/features.py [--cornell PATH] [--no-synth] [--synth-root PATH] [--table-plane]
                                            [--preset lenz] [--compare-with ROOT]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import torch  # noqa: E402

from bnsae import features as fx  # noqa: E402
from bnsae.config import FEATURE_PRESETS, FeatureConfig, feature_preset  # noqa: E402
from versions import alternate, load_other  # noqa: E402  (benchmarks/versions.py)

DEFAULT_CORNELL = Path(__file__).resolve().parents[2] / "shared" / "cornell"


# --------------------------------------------------------------------------- reference
def reference_features(rgb: np.ndarray, depth: np.ndarray, rect: np.ndarray, cfg: FeatureConfig):
    """One rectangle at a time, the obvious way (Lenz steps 2-6). Returns (x, mask) (7,S,S)."""
    from scipy.ndimage import distance_transform_edt
    S = cfg.size
    p1, p2, p3 = rect[0].astype(np.float64), rect[1].astype(np.float64), rect[2].astype(np.float64)
    u, v = p1 - p2, p3 - p2                             # crop frame: columns p2->p1, rows at +90 deg
    w, h = max(np.hypot(*u), 1e-6), max(np.hypot(*v), 1e-6)
    ex = u / w
    ey = np.array([-ex[1], ex[0]])
    o = p2 - (h * ey if v @ ey < 0 else 0.0)
    wi, hi = max(int(round(w)), 1), max(int(round(h)), 1)
    a, b = ex * (w / wi), ey * (h / hi)                 # dst pixel -> src step along x and y
    M = np.array([[a[0], b[0], o[0] + 0.5 * (a[0] + b[0])],
                  [a[1], b[1], o[1] + 0.5 * (a[1] + b[1])]])
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    prgb = cv2.warpAffine(rgb, M, (wi, hi), flags=flags, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    valid = (depth != 0).astype(np.float32)
    pdv = cv2.warpAffine(depth * valid, M, (wi, hi), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    pv = cv2.warpAffine(valid, M, (wi, hi), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    inimg = cv2.warpAffine(np.ones_like(valid), M, (wi, hi), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    d = pdv / np.maximum(pv, 1e-6)
    m = (pv > 0.5) & (inimg > 0.5)
    for _ in range(cfg.outlier_passes):                 # step 3
        if m.any():
            d = d - d[m].mean()
            m = m & (np.abs(d) <= cfg.outlier_sigma * d[m].std())
            if m.any():
                d = d - d[m].mean()
    if m.any() and not m.all():                         # nearest-neighbour hole filling
        _, (ii, jj) = distance_transform_edt(~m, return_indices=True)
        d = d[ii, jj]
    elif not m.any():
        d = np.zeros_like(d)
    gy, gx = np.gradient(d * 1000.0) if min(d.shape) > 1 else (np.zeros_like(d), np.zeros_like(d))
    n = np.stack([-gx, -gy, np.ones_like(d)], -1)       # step 4
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    yuv = (prgb @ fx.YUV_MATRIX.T) / fx.YUV_SCALE       # step 5
    stack = np.concatenate([d[..., None], yuv, n, m[..., None], inimg[..., None]], -1).astype(np.float32)
    s = S / max(wi, hi)                                 # step 6
    nw, nh = max(int(round(wi * s)), 1), max(int(round(hi * s)), 1)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_CUBIC
    parts = [cv2.resize(np.ascontiguousarray(stack[..., c:c + 3]), (nw, nh), interpolation=interp).reshape(nh, nw, -1)
             for c in range(0, stack.shape[-1], 3)]
    r = np.concatenate(parts, -1)
    out = np.zeros((S, S, r.shape[-1]), np.float32)
    oy, ox = (S - nh) // 2, (S - nw) // 2
    out[oy:oy + nh, ox:ox + nw] = r
    x = out[..., :7].transpose(2, 0, 1)
    md, mc = np.clip(out[..., 7], 0, 1), np.clip(out[..., 8], 0, 1)
    mask = np.stack([md, mc, mc, mc, md, md, md])
    return x, mask


# --------------------------------------------------------------------------- parts
def random_rects(n, rng, H=480, W=640):
    from bnsae.data.cornell import rects_from_params
    return rects_from_params(rng.uniform(160, W - 160, n), rng.uniform(120, H - 120, n), rng.uniform(0, np.pi, n),
                             rng.uniform(20, 90, n), rng.uniform(10, 50, n)).astype(np.float32)


def bench_extractor(ds, cfg, per_batch=5000, batches=3, images_per_batch=4, ref_rects=1500):
    rng = np.random.default_rng(0)
    recs = ds.records[: images_per_batch * (batches + 1)]
    data = []
    for k in range(batches + 1):
        rr = recs[k * images_per_batch:(k + 1) * images_per_batch]
        rgb = np.stack([ds.load_rgb(r) for r in rr])
        dep = np.stack([ds.load_depth(r) for r in rr])
        data.append((rgb, dep, random_rects(per_batch, rng), rng.integers(0, len(rr), per_batch)))
    fx.raw_rectangle_features(*data[0], cfg, device="cpu")          # warm-up
    times = []
    for rgb, dep, rects, idx in data[1:]:
        t = time.perf_counter()
        raw = fx.raw_rectangle_features(rgb, dep, rects, idx, cfg, device="cpu")
        times.append(time.perf_counter() - t)
    rate = per_batch / min(times)                                   # best batch: least disturbed by other load
    print(f"batched extractor: {batches} batches of {per_batch} rects (4 images each), per batch "
          + ", ".join(f"{t:.2f}" for t in times) + f" s -> best {rate:,.0f} rects/s, "
          f"mean {batches * per_batch / sum(times):,.0f} rects/s (torch threads {torch.get_num_threads()})")

    rgb, dep, rects, idx = data[-1]
    if cfg.remove_table_plane:      # same per-image table surface as the batched path (not timed: per image)
        dep = np.stack([np.where(d != 0, d - fx.fit_table_surface(d), 0.0).astype(np.float32) for d in dep])
    reference_features(rgb[0], dep[0], rects[0], cfg)                # warm-up
    n = min(ref_rects, len(rects))
    ref, times, block = [], [], 250
    for i0 in range(0, n, block):
        t = time.perf_counter()
        ref += [reference_features(rgb[idx[i]], dep[idx[i]], rects[i], cfg) for i in range(i0, min(n, i0 + block))]
        times.append((min(n, i0 + block) - i0) / (time.perf_counter() - t))
    ref_rate = max(times)
    print(f"per-rectangle reference (OpenCV+numpy): {n} rects in blocks of {block} -> best {ref_rate:,.0f} "
          f"rects/s, worst {min(times):,.0f} rects/s")
    rx = np.stack([r[0] for r in ref])
    bx = raw.x[:n].numpy()
    both = (np.stack([r[1] for r in ref]) > 0.75) & (raw.mask[:n].numpy() > 0.75)
    corr = [np.corrcoef(rx[:, c][both[:, c]], bx[:, c][both[:, c]])[0, 1] for c in range(7)]
    print("agreement batched vs reference (corr. per channel D,Y,U,V,Nx,Ny,Nz on jointly unmasked pixels): "
          + ", ".join(f"{c:.3f}" for c in corr))
    return rate, ref_rate


def bench_detection(ds, cfg, n_rects=5000, n_symmetric=1000, repeats=3):
    """Steps 1-9 on one image, as the search runs them: best of ``repeats`` calls (rects/s)."""
    rng = np.random.default_rng(1)
    rec = ds.records[0]
    rgb, dep = ds.load_rgb(rec), ds.load_depth(rec)
    rects = random_rects(n_rects, rng)
    raw = fx.raw_rectangle_features(rgb, dep, rects[:1000], np.zeros(1000, int), cfg, device="cpu")
    x, m = raw.flat()
    w = fx.FeatureWhitener(mask_threshold=cfg.mask_threshold).fit(fx.casewise_depth_whiten(x, m, cfg), m)
    buf = torch.empty((n_rects, x.shape[1]))
    fx.image_rectangle_features(rgb, dep, rects, w, cfg, device="cpu", out=buf)       # warm-up (and image cache)
    rates = {}
    for name, n, call in (("image_rectangle_features", n_rects,
                           lambda: fx.image_rectangle_features(rgb, dep, rects, w, cfg, device="cpu", out=buf)),
                          ("image_symmetric_inputs", n_symmetric,
                           lambda: fx.image_symmetric_inputs(rgb, dep, rects[:n_symmetric], w, cfg, device="cpu"))):
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            call()
            times.append(time.perf_counter() - t)
        rates[name] = n / min(times)
        print(f"dense per-image path {name}: {n} rects of one image, " + ", ".join(f"{t:.2f}" for t in times)
              + f" s -> best {rates[name]:,.0f} rects/s")
    return rates["image_rectangle_features"], rates["image_symmetric_inputs"]


def compare_versions(ds, cfg, root: Path, repeats=15, n_rects=3000, n_symmetric=600):
    """This checkout's extractor against the one at ``root``, in one process, call by call
    alternately (the order swapped every round, so drifting load hits both alike): the ratio
    other / this of the median seconds per call (> 1: this checkout is faster)."""
    o = load_other(root, "features", "config")
    other = o.features
    print(f"comparing with {o.root}")
    ocfg = o.config.FeatureConfig(**dataclasses.asdict(cfg))
    rng = np.random.default_rng(2)
    recs = ds.records[:4]
    rgbs = np.stack([ds.load_rgb(r) for r in recs])
    deps = np.stack([ds.load_depth(r) for r in recs])
    rects, idx = random_rects(n_rects, rng), rng.integers(0, len(recs), n_rects)
    raw = fx.raw_rectangle_features(rgbs[0], deps[0], rects[:1000], np.zeros(1000, int), cfg, device="cpu")
    x, m = raw.flat()
    xw = fx.casewise_depth_whiten(x, m, cfg)
    state = fx.FeatureWhitener(mask_threshold=cfg.mask_threshold).fit(xw, m).state_dict()
    clock = time.process_time if torch.get_num_threads() == 1 else time.perf_counter

    def calls(lib, c):
        w, buf = lib.FeatureWhitener.from_state_dict(state), torch.empty((n_rects, x.shape[1]))
        rgb, dep = rgbs[0], deps[0]
        return {"raw_rectangle_features": lambda: lib.raw_rectangle_features(rgbs, deps, rects, idx, c, device="cpu"),
                "image_rectangle_features": lambda: lib.image_rectangle_features(rgb, dep, rects, w, c, device="cpu",
                                                                                  out=buf),
                "image_symmetric_inputs": lambda: lib.image_symmetric_inputs(rgb, dep, rects[:n_symmetric], w, c,
                                                                              device="cpu")}
    mine, theirs = calls(fx, cfg), calls(other, ocfg)
    ratios = {}
    kind = "CPU" if clock is time.process_time else "wall"
    for name in mine:
        r = alternate(mine[name], theirs[name], repeats, clock)
        ratios[name] = r["ratio"]
        print(f"{name}: median {r['other_median']:.4f} s (other) vs {r['this_median']:.4f} s (this), "
              f"ratio {r['ratio']:.3f}, paired {r['geomean_ratio']:.3f} [{r['ratio_low']:.3f}, {r['ratio_high']:.3f}] "
              f"({kind} time, {repeats} calls each)")
    return ratios


def bench_synth(cfg, synth_root: Path | None = None):
    try:
        from bnsae.data.twin import write_synthetic_dataset
        from bnsae.data.cornell import load_dataset
    except ImportError as e:
        print(f"synthetic part skipped: bnsae.data.twin not importable ({e})")
        return None, None, None
    with tempfile.TemporaryDirectory(prefix="bnsae-bench-") as tmp:
        os.environ["BNSAE_HOME"] = str(Path(tmp) / "home")
        synth_s = None
        if synth_root is None:
            t = time.perf_counter()
            root = write_synthetic_dataset(Path(tmp) / "synth", images=885, seed=0, progress=False)
            synth_s = time.perf_counter() - t
            print(f"synthetic 885-image set written in {synth_s:.1f} s")
        else:
            root = synth_root
            print(f"synthetic set reused: {root}")
        ds = load_dataset(root)
        t = time.perf_counter()
        fs = fx.dataset_features(ds, cfg, device="cpu", progress=False)
        features_s = time.perf_counter() - t
        print(f"dataset_features first call: {len(fs)} rects, skipped {fs.skipped} images, {features_s:.1f} s")
        t = time.perf_counter()
        fs2 = fx.dataset_features(load_dataset(root), cfg, device="cpu", progress=False)
        cached_s = time.perf_counter() - t
        print(f"dataset_features cached call (incl. load_dataset): {cached_s:.2f} s, {len(fs2)} rects")
    return synth_s, features_s, cached_s


def table_plane_effect(ds, cfg):
    """Logistic regression on whitened features, 5-fold image-wise CV, with/without the table plane."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import GroupKFold
    res = {}
    for flag in (False, True):
        c = dataclasses.replace(cfg, remove_table_plane=flag)
        fs = fx.dataset_features(ds, c, device="cpu", cache=False, progress=False)
        accs = {"all": [], "depth+normals": []}
        for tr, te in GroupKFold(5).split(fs.x, fs.y, fs.image_ids):
            xtr, _, xte, _, _ = fx.prepare_inputs(fs.subset(tr), fs.subset(te), c)
            for name, cols in (("all", slice(None)), ("depth+normals", np.r_[0:576, 4 * 576:7 * 576])):
                clf = LogisticRegression(C=0.01, max_iter=2000).fit(xtr[:, cols], fs.y[tr])
                accs[name].append(clf.score(xte[:, cols], fs.y[te]))
        res[flag] = {k: (np.mean(v), np.std(v)) for k, v in accs.items()}
        print(f"remove_table_plane={flag}: " + "; ".join(
            f"{k} features {100 * m:.1f} +- {100 * s:.1f} %" for k, (m, s) in res[flag].items()))
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cornell", type=Path, default=DEFAULT_CORNELL)
    ap.add_argument("--no-synth", action="store_true")
    ap.add_argument("--synth-root", type=Path, default=None,
                    help="an existing synthetic set to time dataset_features on (instead of writing one)")
    ap.add_argument("--table-plane", action="store_true")
    ap.add_argument("--per-batch", type=int, default=5000)
    ap.add_argument("--compare-with", type=Path, default=None, metavar="ROOT",
                    help="also time another checkout's extractor (e.g. the code before a change) in this process, "
                         "call by call alternately with this one, and print the ratios")
    ap.add_argument("--compare-repeats", type=int, default=15, help="calls of each version per function (--compare-with)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--preset", choices=FEATURE_PRESETS, default="default",
                    help="feature preset measured (the reference is the same per-rectangle OpenCV path)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs "
          "(timings are best-of blocks; other load on the machine lowers them)")
    cfg = feature_preset(args.preset) if args.preset != "default" else FeatureConfig()
    print(f"feature preset: {cfg.preset} (remove_table_plane={cfg.remove_table_plane})")
    out = dict(preset=cfg.preset, rects_per_s=None, detection_rects_per_s=None, symmetric_rects_per_s=None,
               reference_rects_per_s=None, speedup=None, synth_seconds=None, features_seconds=None,
               cached_load_seconds=None, load_avg_start=round(os.getloadavg()[0], 2))
    if (args.cornell / "01").is_dir():
        from bnsae.data.cornell import load_dataset
        ds = load_dataset(args.cornell)
        rate, ref = bench_extractor(ds, cfg, per_batch=args.per_batch)
        det, sym = bench_detection(ds, cfg)
        out.update(rects_per_s=round(rate, 1), detection_rects_per_s=round(det, 1), symmetric_rects_per_s=round(sym, 1),
                   reference_rects_per_s=round(ref, 1), speedup=round(rate / ref, 2))
        if args.compare_with is not None:
            ratios = compare_versions(ds, cfg, args.compare_with, repeats=args.compare_repeats)
            out["ratio_other_over_this"] = {k: round(v, 3) for k, v in ratios.items()}
        if args.table_plane:
            table_plane_effect(ds, cfg)
    else:
        print(f"extractor part skipped: real Cornell sample not found at {args.cornell}")
    if args.no_synth:
        print("synthetic part skipped: --no-synth")
    else:
        s, f, c = bench_synth(cfg, args.synth_root)
        out.update(synth_seconds=None if s is None else round(s, 2),
                   features_seconds=None if f is None else round(f, 2),
                   cached_load_seconds=None if c is None else round(c, 3))
    out["load_avg_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
