"""Table I baselines: chance, rectangle shape alone, Jiang-style hand-crafted features, +FPFH.

**These are approximations.** The Jiang et al. 2011 features ("Efficient
grasping from RGBD images: learning using a new rectangle representation",
ICRA 2011) are rebuilt here from the description recalled in the literature
(docs/method.md s.7), not from their code, which we do not have. Numbers they
produce are this project's, not Jiang's 84.7% / 89.6%.

Baselines (names used everywhere, :data:`BASELINES`), each an sklearn-style
estimator with ``fit(X, y)``, ``predict_proba(X)``, ``predict(X)``, ``score``:

* ``chance``: a seeded uniform random score (accuracy ~50%); X only gives N.
* ``shape``: width, height and aspect ratio of the rectangle
  (:func:`shape_features`), standardised, logistic regression. Cornell's
  negatives were drawn with other proportions than its positives, so this
  shortcut alone scores ~88% on the real sample (docs/method.md s.2); every table
  carries it. X may be the rectangles ``(N, 4, 2)`` or their ``(N, 3)`` features.
* ``jiang``: X from :func:`jiang_features`. Per image, once:
  the image in YCbCr and 17 filter responses -- the 9 Laws masks (outer
  products of L3 = [1 2 1], E3 = [-1 0 1], S3 = [-1 2 -1]) and 6 oriented
  edge filters (5x5 derivative of an elongated Gaussian, gradient direction
  0, 30, ..., 150 deg, image coordinates) on Y, and Cb, Cr smoothed by L3L3.
  Each rectangle's response maps and depth are sampled on a ``crop_size``
  grid (``bnsae.features.crop_rectangles``, stretched to a square: crop
  columns along p1->p2, the closing direction) and split into thirds along
  p1->p2: plate, middle, plate. Per part: a histogram of each response
  (``filter_bins`` = 5) and of depth relative to the rectangle's median depth
  (``depth_bins`` = 15), plus part-to-part depth comparisons (middle minus
  plates, ...). Scored by :func:`linear_svm`.
* ``jiang+fpfh``: ``jiang`` plus the 33-bin Fast Point Feature Histogram
  (Open3D) averaged over the 3-D points inside the rectangle.

Histogram bin edges are fitted on the training set, inside the estimator:
:func:`jiang_features` stores *fine* fixed-edge histograms (41 bins per filter
response on an asinh scale, 61 for relative depth), and
:class:`HistogramBinning` merges adjacent fine bins into 5 (15) coarse bins of
equal training mass when the estimator is fitted. A merged histogram equals
the histogram with those coarse edges, so features can be computed once for
the whole dataset and any split fitted on them without test data deciding
the edges.

Point clouds (decision): by default (``fpfh_source="cloud"``) FPFH uses the
image's own point cloud (``pcdNNNN.txt``) only. Rectangles of images without
one are *skipped*: left out of the returned rows, counted in ``skipped`` and
warned about, never filled with zeros. The real sample ships no point clouds,
so ``jiang+fpfh`` has no number on it; the synthetic set has a few clouds.
``fpfh_source="depth"`` instead back-projects the depth image with assumed
Kinect intrinsics (fx = fy = 525, cx = 319.5, cy = 239.5; depth read as range
along the pixel's ray): a made-up geometry, to be labelled as such wherever used.

The linear SVM (:func:`linear_svm`) is StandardScaler + LinearSVC, no class
weights, C = ``BaselineConfig.svm_C`` = 0.01 (chosen for the Jiang features by
image-wise 5-fold CV on the real sample, 3 fold seeds, C in 1e-3..1: 87.4% at
C = 0.003-0.01, 86.7% at 0.03, 85.8-85.9% for C >= 0.1 and at 1e-3). Not
re-tuned for other features. Its ``predict_proba`` is the logistic of the
decision value, a monotone score, not a calibrated probability.

Costs (2-core CPU): Jiang features of the 61-image real sample 2-9 s; FPFH
about 2.5 s per 640x480 cloud at stride 2 (8 s at stride 1).
"""
from __future__ import annotations

import math
import sys
import warnings

import numpy as np
import torch
import torch.nn.functional as F
from sklearn.base import BaseEstimator, ClassifierMixin, TransformerMixin
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.svm import LinearSVC
from tqdm.auto import tqdm

from . import config
from .data.cornell import rect_params
from .features import crop_rectangles

BASELINES = ("chance", "shape", "jiang", "jiang+fpfh")

# Fine (fixed-edge) histograms stored by jiang_features; odd counts put 0 mid-bin,
# so a sign flip of a response mirrors its histogram exactly.
FILTER_FINE_BINS = 41
DEPTH_FINE_BINS = 61
FILTER_SCALE = 0.01        # asinh knee of the filter-response scale (responses lie in [-1, 1])
DEPTH_SCALE_M = 0.002      # asinh knee of the relative-depth scale (m) ...
DEPTH_RANGE_M = 0.15       # ... clipped at +-15 cm
N_PARTS = 3
N_FILTERS = 17
FPFH_BINS = 33
DEPTH_COMPARISONS = ("mean_plate1", "mean_middle", "mean_plate2", "std_plate1", "std_middle", "std_plate2",
                     "middle-plate1", "middle-plate2", "middle-plates", "|plate1-plate2|",
                     "valid_plate1", "valid_middle", "valid_plate2")

L3 = np.array([1.0, 2.0, 1.0])
E3 = np.array([-1.0, 0.0, 1.0])
S3 = np.array([-1.0, 2.0, -1.0])
EDGE_ANGLES_DEG = (0, 30, 60, 90, 120, 150)


# --------------------------------------------------------------------------- filters
def laws_masks():
    """The 9 Laws masks ``(9, 3, 3)`` (unnormalised) and their names.

    Mask ``AB = outer(A, B)``: A runs down the rows, B along the columns, for
    A, B in (L3, E3, S3); ``L3E3`` is a horizontal (x) derivative.
    """
    vecs = {"L3": L3, "E3": E3, "S3": S3}
    names, masks = [], []
    for a, va in vecs.items():
        for b, vb in vecs.items():
            names.append(a + b)
            masks.append(np.outer(va, vb))
    return np.stack(masks), names


def edge_filters(angles_deg=EDGE_ANGLES_DEG, size: int = 5, sigma_across: float = 1.0,
                 sigma_along: float = 2.0):
    """Oriented edge filters ``(len(angles), size, size)``, each L1-normalised.

    ``K[dy, dx] = u exp(-u^2 / 2 sa^2 - v^2 / 2 sb^2)`` with ``u = dx cos t + dy sin t``
    (across the edge, along the gradient direction t; image coordinates, y down)
    and ``v = -dx sin t + dy cos t`` (along the edge). Used as a correlation, the
    response is positive where intensity grows along direction t.
    """
    r = size // 2
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1].astype(np.float64)
    out = []
    for a in angles_deg:
        t = math.radians(a)
        u = dx * math.cos(t) + dy * math.sin(t)
        v = -dx * math.sin(t) + dy * math.cos(t)
        k = u * np.exp(-u ** 2 / (2 * sigma_across ** 2) - v ** 2 / (2 * sigma_along ** 2))
        k[np.abs(k) < 1e-12] = 0.0
        out.append(k / np.abs(k).sum())
    return np.stack(out)


def filter_bank(cfg: config.BaselineConfig | None = None):
    """The 17 filters as one ``(17, 5, 5)`` array, their names and the input channel of each.

    Laws masks and edge filters (L1-normalised, so responses of an image in
    [0, 1] lie in [-1, 1]) act on Y (channel 0); the last two are L3L3
    smoothing of Cb (1) and Cr (2).
    """
    cfg = cfg or config.profile().baselines
    laws, lnames = laws_masks()
    bank = np.zeros((N_FILTERS, 5, 5))
    bank[:9, 1:4, 1:4] = laws / np.abs(laws).sum(axis=(1, 2), keepdims=True)
    bank[9:15] = edge_filters(EDGE_ANGLES_DEG, 5, cfg.edge_sigma_across, cfg.edge_sigma_along)
    bank[15:, 1:4, 1:4] = np.outer(L3, L3) / 16.0
    names = lnames + [f"edge{a}" for a in EDGE_ANGLES_DEG] + ["Cb", "Cr"]
    channel = np.array([0] * 15 + [1, 2])
    return bank, names, channel


def ycbcr(rgb) -> torch.Tensor:
    """``(B, 3, H, W)`` Y, Cb - 0.5, Cr - 0.5 (ITU-R BT.601, full range, in [0, 1] units) from uint8 RGB ``(B, H, W, 3)``."""
    x = torch.as_tensor(np.asarray(rgb), dtype=torch.float32) / 255.0      # (B, H, W, 3)
    m = torch.tensor([[0.299, 0.587, 0.114],
                      [-0.168736, -0.331264, 0.5],
                      [0.5, -0.418688, -0.081312]], dtype=torch.float32)
    return torch.einsum("bhwc,kc->bkhw", x, m)                               # (B, 3, H, W)


def filter_responses(rgb, cfg: config.BaselineConfig | None = None, device=None) -> torch.Tensor:
    """The 17 response maps ``(B, 17, H, W)`` of uint8 RGB images ``(B, H, W, 3)`` (replicate padding)."""
    device = device or config.device()
    bank, _, channel = filter_bank(cfg)
    x = ycbcr(rgb).to(device)                                                # (B, 3, H, W)
    x = F.pad(x, (2, 2, 2, 2), mode="replicate")
    w = torch.as_tensor(bank, dtype=torch.float32, device=device)[:, None]  # (17, 1, 5, 5)
    y = F.conv2d(x[:, :1], w[:15])                                           # (B, 15, H, W) on Y
    c = F.conv2d(x[:, 1:], w[15:], groups=2)                                 # (B, 2, H, W) on Cb, Cr
    return torch.cat([y, c], dim=1)


# --------------------------------------------------------------------------- shape
def shape_features(rects) -> np.ndarray:
    """``(N, 3)`` float64: width ``|p1p2|`` (opening), height ``|p2p3|``, width / height."""
    _, _, _, w, h = rect_params(rects)
    return np.stack([w, h, w / np.maximum(h, 1e-9)], axis=1)


# --------------------------------------------------------------------------- Jiang features
def jiang_layout(with_fpfh: bool = False) -> dict:
    """Column slices of :func:`jiang_features` output and the shapes of its blocks.

    ``filters``: ``(3 parts, 17 filters, 41 fine bins)``, C order; ``depth``:
    ``(3 parts, 61 fine bins)``; ``comparisons``: :data:`DEPTH_COMPARISONS`;
    ``fpfh``: 33 (only ``with_fpfh``). Parts are plate, middle, plate along p1->p2.
    """
    nf = N_PARTS * N_FILTERS * FILTER_FINE_BINS
    nd = N_PARTS * DEPTH_FINE_BINS
    nc = len(DEPTH_COMPARISONS)
    out = {"filters": slice(0, nf), "depth": slice(nf, nf + nd), "comparisons": slice(nf + nd, nf + nd + nc),
           "filters_shape": (N_PARTS, N_FILTERS, FILTER_FINE_BINS), "depth_shape": (N_PARTS, DEPTH_FINE_BINS)}
    width = nf + nd + nc
    if with_fpfh:
        out["fpfh"] = slice(width, width + FPFH_BINS)
        width += FPFH_BINS
    out["width"] = width
    return out


def _crop(*args, **kwargs):
    return crop_rectangles(*args, **kwargs)


def _fine_bin(x: torch.Tensor, scale: float, limit: float, bins: int) -> torch.Tensor:
    """Fixed fine bin of each value: uniform in asinh(x / scale) over [-limit, limit], ends clamped."""
    u = torch.asinh(x / scale) / math.asinh(limit / scale)                  # [-1, 1] inside the limit
    return ((u + 1) * (bins / 2)).floor().clamp_(0, bins - 1).long()


def _rect_features(resp: torch.Tensor, depth: torch.Tensor, dvalid: torch.Tensor, inside: torch.Tensor):
    """Per-rectangle fine histograms and depth comparisons from crops.

    resp ``(N, 17, S, S)``, depth ``(N, S, S)`` (m), dvalid and inside ``(N, S, S)`` bool.
    Returns ``(features (N, D) float32, has_depth (N,) bool)``.
    """
    n, c, s, _ = resp.shape
    part = (torch.arange(s, device=resp.device) * N_PARTS) // s                # (S,) thirds along crop x
    part = part.view(1, 1, 1, s)
    w = inside.float()                                                          # (N, S, S)

    # filter-response histograms, all rectangles, parts and filters in one scatter
    b = _fine_bin(resp, FILTER_SCALE, 1.0, FILTER_FINE_BINS)                    # (N, 17, S, S)
    chan = torch.arange(c, device=resp.device).view(1, c, 1, 1)
    idx = (part * c + chan) * FILTER_FINE_BINS + b                              # (N, 17, S, S)
    hf = torch.zeros(n, N_PARTS * c * FILTER_FINE_BINS, device=resp.device)
    hf.scatter_add_(1, idx.reshape(n, -1), w[:, None].expand(-1, c, -1, -1).reshape(n, -1))
    hf = hf.view(n, N_PARTS, c, FILTER_FINE_BINS)
    hf = hf / hf.sum(-1, keepdim=True).clamp_min(1e-12)

    # depth relative to the rectangle's median (valid pixels inside the image)
    dv = dvalid & inside                                                        # (N, S, S)
    has_depth = dv.flatten(1).any(1)
    med = torch.where(dv, depth, torch.nan).flatten(1).nanmedian(dim=1).values  # (N,)
    rel = torch.where(dv, depth - med.nan_to_num(0.0)[:, None, None], torch.zeros(()))
    bd = _fine_bin(rel, DEPTH_SCALE_M, DEPTH_RANGE_M, DEPTH_FINE_BINS)           # (N, S, S)
    idx = part.view(1, 1, s) * DEPTH_FINE_BINS + bd
    wd = dv.float()
    hd = torch.zeros(n, N_PARTS * DEPTH_FINE_BINS, device=resp.device)
    hd.scatter_add_(1, idx.reshape(n, -1), wd.reshape(n, -1))
    hd = hd.view(n, N_PARTS, DEPTH_FINE_BINS)
    hd = hd / hd.sum(-1, keepdim=True).clamp_min(1e-12)

    # part-to-part depth comparisons
    onehot = F.one_hot(part.view(s), N_PARTS).float()                           # (S, 3)
    cnt = torch.einsum("nij,jp->np", wd, onehot)                                # (N, 3) valid pixels per part
    tot = torch.einsum("nij,jp->np", w, onehot).clamp_min(1e-12)
    mean = torch.einsum("nij,jp->np", rel * wd, onehot) / cnt.clamp_min(1e-12)
    sq = torch.einsum("nij,jp->np", rel ** 2 * wd, onehot) / cnt.clamp_min(1e-12)
    std = (sq - mean ** 2).clamp_min(0).sqrt()
    m0, m1, m2 = mean.unbind(1)
    comp = torch.stack([m0, m1, m2, *std.unbind(1), m1 - m0, m1 - m2, m1 - (m0 + m2) / 2,
                        (m0 - m2).abs(), *(cnt / tot).unbind(1)], dim=1)       # (N, 13)
    feats = torch.cat([hf.flatten(1), hd.flatten(1), comp], dim=1)
    return feats.float(), has_depth


def _points_from_depth(depth: np.ndarray, intrinsics) -> np.ndarray:
    """Back-project a range image with assumed pinhole intrinsics: ``(H, W, 3)`` m, NaN where depth is 0."""
    fx, fy, cx, cy = intrinsics
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    ray = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    pts = ray * depth[..., None]
    pts[depth <= 0] = np.nan
    return pts.astype(np.float32)


def fpfh_map(points: np.ndarray, cfg: config.BaselineConfig | None = None):
    """FPFH (33 bins, Open3D) of every ``stride``-th pixel's 3-D point.

    ``points``: ``(H, W, 3)`` metres, NaN where none. Normals: hybrid KD search
    (``fpfh_normal_radius_m``, 30 neighbours), oriented towards the cloud
    origin (the camera). Returns ``(fpfh (33, H/s, W/s) float32, valid (H/s, W/s) bool)``
    on the subsampled grid: grid cell (i, j) is pixel (s*i, s*j).
    """
    import open3d as o3d
    cfg = cfg or config.profile().baselines
    s = cfg.fpfh_stride
    pts = np.asarray(points, dtype=np.float64)[::s, ::s]                     # (h, w, 3)
    valid = np.isfinite(pts).all(-1)
    out = np.zeros((FPFH_BINS,) + valid.shape, np.float32)
    if valid.sum() < 5:
        return out, np.zeros_like(valid)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[valid]))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_normal_radius_m, max_nn=30))
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_radius_m, max_nn=100))
    out[:, valid] = np.asarray(fpfh.data, dtype=np.float32)                  # (33, M)
    return out, valid


def _select(ds, records_or_indices):
    """Records to process and the global row offset (in ``ds.rectangles()`` order) of each."""
    offsets, start = {}, 0
    for i, r in enumerate(ds.records):
        offsets[id(r)] = start
        start += len(r.pos) + len(r.neg)
    if records_or_indices is None:
        recs = list(ds.records)
    else:
        recs = [ds.records[int(x)] if isinstance(x, (int, np.integer)) else x for x in records_or_indices]
        if any(id(r) not in offsets for r in recs):
            raise ValueError("records_or_indices holds a record that is not one of ds.records")
        recs = sorted(recs, key=lambda r: offsets[id(r)])
    return recs, [offsets[id(r)] for r in recs], start


def _image_features(resp, depth, cloud, rects, cfg, device, skip):
    """Features of all rectangles of one image: one crop call for the 17 responses + depth, one for FPFH.

    (One image per call: all its rectangles are cropped at once.)
    """
    s_out = cfg.crop_size
    rects_t = torch.as_tensor(rects, dtype=torch.float32, device=device)                       # (N, 4, 2)
    index_t = torch.zeros(len(rects), dtype=torch.long, device=device)                         # (N,)
    d = torch.as_tensor(depth, dtype=torch.float32, device=device)[None, None]                 # (1, 1, H, W)
    v = (d > 0).float()
    maps = torch.cat([resp, d * v, v], dim=1)                                                  # (1, 19, H, W)
    crops, inside = _crop(maps, rects_t, index_t, s_out, keep_aspect=False, oversample=1,
                          mode="bilinear")                                                      # (N, 19, S, S)
    vc = crops[:, N_FILTERS + 1]
    depth_c = crops[:, N_FILTERS] / vc.clamp_min(1e-6)
    f, has_depth = _rect_features(crops[:, :N_FILTERS], depth_c, vc > 0.5, inside[:, 0] > 0.5)
    ok = has_depth.cpu().numpy()
    skip("no depth inside the rectangle", (~ok).sum())
    if cloud is not None:
        st = cfg.fpfh_stride
        fm = torch.as_tensor(np.concatenate([cloud[0], cloud[1][None].astype(np.float32)]),
                             device=device)[None]                                              # (1, 34, H/s, W/s)
        fc, fin = _crop(fm, rects_t / st, index_t, s_out, keep_aspect=False, oversample=1,
                        mode="bilinear")                                                        # (N, 34, S, S)
        w = (fin[:, 0] > 0.5).float()                                                          # (N, S, S)
        num = torch.einsum("ncij,nij->nc", fc[:, :FPFH_BINS], w)          # FPFH map is 0 where no point
        cnt = (fc[:, FPFH_BINS] * w).flatten(1).sum(1)                     # sampled point weight
        pts_ok = (cnt > 0.5).cpu().numpy()
        skip("no 3-D points inside the rectangle", (ok & ~pts_ok).sum())
        ok = ok & pts_ok
        f = torch.cat([f, num / cnt.clamp_min(1e-6)[:, None]], dim=1)
    return f.cpu().numpy(), ok


def jiang_features(ds, records_or_indices=None, with_fpfh: bool = False, progress: bool = True,
                   cfg: config.BaselineConfig | None = None, device=None):
    """Jiang-style features of every rectangle of the selected images (an approximation, see module doc).

    ``records_or_indices``: image records of ``ds`` or their indices in
    ``ds.records`` (default: all). Returns ``(F, kept_index, skipped)``:
    ``F (N_kept, D)`` float32 laid out as :func:`jiang_layout` (fine
    histograms: pass them to ``make_baseline("jiang")``, which fits the coarse
    bins); ``kept_index (N_kept,)``: row positions in ``ds.rectangles()`` (so
    ``labels = ds.rectangles().label.values[kept_index]``), increasing;
    ``skipped``: how many selected rectangles have no row (no depth in the
    image or inside the rectangle; with FPFH also no point cloud or no points
    inside). Skips are warned about with their reasons.

    Per batch of ``images_per_batch`` images: the 17 response maps computed
    once (``filter_responses``, one conv per batch); per image: one
    ``crop_rectangles`` call for the responses and depth of all its
    rectangles (one more for FPFH). No per-rectangle Python loop.
    """
    cfg = cfg or config.profile().baselines
    device = device or config.device()
    recs, offsets, _ = _select(ds, records_or_indices)
    reasons: dict[str, int] = {}
    feats, kept = [], []
    batches = [list(range(i, min(i + cfg.images_per_batch, len(recs))))
               for i in range(0, len(recs), cfg.images_per_batch)]
    it = batches
    if progress:
        try:
            it = tqdm(batches, desc="jiang+fpfh features" if with_fpfh else "jiang features",
                      unit="batch", file=sys.stderr)
        except ImportError:
            pass

    def skip(reason, k):
        if k:
            reasons[reason] = reasons.get(reason, 0) + int(k)

    for batch in it:
        rgbs, depths, clouds, members = [], [], [], []
        for i in batch:
            rec = recs[i]
            n_r = len(rec.pos) + len(rec.neg)
            if n_r == 0:
                continue
            depth = ds.load_depth(rec)
            if depth is None:
                skip("image has no depth", n_r)
                continue
            cloud = None
            if with_fpfh:
                if cfg.fpfh_source == "cloud":
                    pts = ds.load_points(rec)
                elif cfg.fpfh_source == "depth":
                    pts = _points_from_depth(depth, cfg.intrinsics)
                else:
                    raise ValueError(f"fpfh_source must be 'cloud' or 'depth', not {cfg.fpfh_source!r}")
                if pts is None:
                    skip("image has no point cloud", n_r)
                    continue
                cloud = fpfh_map(pts, cfg)
            rgbs.append(ds.load_rgb(rec))
            depths.append(depth)
            clouds.append(cloud)
            members.append(i)
        if not members:
            continue
        with torch.no_grad():
            resp = filter_responses(np.stack(rgbs), cfg, device)                                # (B, 17, H, W)
            for b, i in enumerate(members):
                rec = recs[i]
                rects = np.concatenate([rec.pos, rec.neg]).reshape(-1, 4, 2)
                rows = offsets[i] + np.arange(len(rects))
                f, ok = _image_features(resp[b:b + 1], depths[b], clouds[b], rects, cfg, device, skip)
                feats.append(f[ok])
                kept.append(rows[ok])
            del resp

    width = jiang_layout(with_fpfh)["width"]
    out = np.concatenate(feats).astype(np.float32) if feats else np.zeros((0, width), np.float32)
    kept_index = np.concatenate(kept).astype(np.int64) if kept else np.zeros(0, np.int64)
    skipped = sum(reasons.values())
    if skipped:
        what = ", ".join(f"{k}: {v}" for k, v in reasons.items())
        warnings.warn(f"jiang_features{'(with_fpfh)' if with_fpfh else ''}: {skipped} of "
                      f"{skipped + len(kept_index)} rectangles skipped ({what})", stacklevel=2)
    if not np.isfinite(out).all():
        raise FloatingPointError("jiang_features produced non-finite values")
    return out, kept_index, skipped


# --------------------------------------------------------------------------- estimators
class HistogramBinning(TransformerMixin, BaseEstimator):
    """Merge the fine histograms of :func:`jiang_features` into coarse bins fitted on training data.

    For each of the 17 filters (and for depth) the fine-bin mass is pooled
    over training rectangles and parts, and the coarse edges are put at the
    fine-bin boundaries nearest to its ``1/k, 2/k, ...`` quantiles (fewer bins
    where the mass sits in few fine bins). Comparisons and FPFH pass through.
    """

    def __init__(self, filter_bins: int = 5, depth_bins: int = 15):
        self.filter_bins = filter_bins
        self.depth_bins = depth_bins

    @staticmethod
    def _starts(mass: np.ndarray, k: int) -> np.ndarray:
        cum = np.cumsum(mass) / max(mass.sum(), 1e-12)
        cuts = np.searchsorted(cum, np.arange(1, k) / k, side="left") + 1
        return np.unique(np.concatenate([[0], cuts[cuts < len(mass)]]))

    def fit(self, X, y=None):
        X = np.asarray(X, dtype=np.float64)
        lay = jiang_layout(False)
        if X.shape[1] not in (lay["width"], lay["width"] + FPFH_BINS):
            raise ValueError(f"expected jiang_features columns ({lay['width']} or +{FPFH_BINS}), got {X.shape[1]}")
        hf = X[:, lay["filters"]].reshape((-1,) + lay["filters_shape"])
        hd = X[:, lay["depth"]].reshape((-1,) + lay["depth_shape"])
        self.filter_starts_ = [self._starts(hf[:, :, c].sum((0, 1)), self.filter_bins) for c in range(N_FILTERS)]
        self.depth_starts_ = self._starts(hd.sum((0, 1)), self.depth_bins)
        self.n_features_in_ = X.shape[1]
        return self

    def transform(self, X):
        X = np.asarray(X, dtype=np.float64)
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"fitted on {self.n_features_in_} columns, got {X.shape[1]}")
        lay = jiang_layout(False)
        hf = X[:, lay["filters"]].reshape((-1,) + lay["filters_shape"])
        hd = X[:, lay["depth"]].reshape((-1,) + lay["depth_shape"])
        parts = [np.add.reduceat(hf[:, :, c], st, axis=-1).reshape(len(X), -1)
                 for c, st in enumerate(self.filter_starts_)]
        parts.append(np.add.reduceat(hd, self.depth_starts_, axis=-1).reshape(len(X), -1))
        parts.append(X[:, lay["comparisons"].start:])                 # comparisons (+ FPFH)
        return np.concatenate(parts, axis=1)


class ScoredLinearSVC(LinearSVC):
    """LinearSVC with ``predict_proba`` = logistic of the decision value (a monotone score, uncalibrated)."""

    def predict_proba(self, X):
        p = 1.0 / (1.0 + np.exp(-np.clip(self.decision_function(X), -50, 50)))
        return np.stack([1 - p, p], axis=1)


def linear_svm(seed: int = 0, C: float | None = None, cfg: config.BaselineConfig | None = None) -> Pipeline:
    """StandardScaler + linear SVM (no class weights), C = ``BaselineConfig.svm_C`` unless given.

    Also the scorer of the neural models' top-layer features (Table I's SVM column).
    """
    cfg = cfg or config.profile().baselines
    return Pipeline([("scale", StandardScaler()),
                     ("svm", ScoredLinearSVC(C=cfg.svm_C if C is None else C, dual="auto",
                                             max_iter=cfg.svm_max_iter, random_state=seed))])


class ChanceBaseline(ClassifierMixin, BaseEstimator):
    """Uniform random score from ``seed`` (the same X length gives the same scores)."""

    def __init__(self, seed: int = 0):
        self.seed = seed

    def fit(self, X, y=None):
        self.classes_ = np.array([0, 1])
        return self

    def predict_proba(self, X):
        p = np.random.default_rng(self.seed).random(len(X))
        return np.stack([1 - p, p], axis=1)

    def predict(self, X):
        return (self.predict_proba(X)[:, 1] > 0.5).astype(int)


def _as_shape(X) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim == 3 and X.shape[1:] == (4, 2):
        return shape_features(X)
    if X.ndim == 2 and X.shape[1] == 3:
        return X
    raise ValueError(f"shape baseline takes rectangles (N, 4, 2) or shape features (N, 3), got {X.shape}")


class ShapeBaseline(ClassifierMixin, BaseEstimator):
    """Width, height, aspect ratio -> standardised logistic regression (the shape shortcut)."""

    def __init__(self, seed: int = 0, C: float = 1.0):
        self.seed = seed
        self.C = C

    def fit(self, X, y):
        self.model_ = Pipeline([("scale", StandardScaler()),
                                ("logreg", LogisticRegression(C=self.C, max_iter=1000, random_state=self.seed))])
        self.model_.fit(_as_shape(X), np.asarray(y))
        self.classes_ = self.model_.classes_
        return self

    def decision_function(self, X):
        return self.model_.decision_function(_as_shape(X))

    def predict_proba(self, X):
        return self.model_.predict_proba(_as_shape(X))

    def predict(self, X):
        return self.model_.predict(_as_shape(X))


class JiangBaseline(ClassifierMixin, BaseEstimator):
    """Jiang-style features (fine histograms from :func:`jiang_features`) -> coarse bins fitted here -> linear SVM."""

    def __init__(self, seed: int = 0, C: float = 0.01, filter_bins: int = 5, depth_bins: int = 15,
                 with_fpfh: bool = False):
        self.seed = seed
        self.C = C
        self.filter_bins = filter_bins
        self.depth_bins = depth_bins
        self.with_fpfh = with_fpfh

    def _check(self, X):
        X = np.asarray(X)
        want = jiang_layout(self.with_fpfh)["width"]
        if X.ndim != 2 or X.shape[1] != want:
            raise ValueError(f"{'jiang+fpfh' if self.with_fpfh else 'jiang'} expects jiang_features("
                             f"with_fpfh={self.with_fpfh}) rows of {want} columns, got {X.shape}")
        return X

    def fit(self, X, y):
        X = self._check(X)
        self.model_ = Pipeline([("bins", HistogramBinning(self.filter_bins, self.depth_bins)),
                                *linear_svm(self.seed, self.C).steps])
        self.model_.fit(X, np.asarray(y))
        self.classes_ = self.model_.classes_
        return self

    def decision_function(self, X):
        return self.model_.decision_function(self._check(X))

    def predict_proba(self, X):
        return self.model_.predict_proba(self._check(X))

    def predict(self, X):
        return self.model_.predict(self._check(X))


def make_baseline(name: str, seed: int = 0, cfg: config.BaselineConfig | None = None):
    """A fresh, unfitted estimator for one of :data:`BASELINES`."""
    cfg = cfg or config.profile().baselines
    if name == "chance":
        return ChanceBaseline(seed)
    if name == "shape":
        return ShapeBaseline(seed, C=cfg.shape_C)
    if name in ("jiang", "jiang+fpfh"):
        return JiangBaseline(seed, C=cfg.svm_C, filter_bins=cfg.filter_bins, depth_bins=cfg.depth_bins,
                             with_fpfh=name == "jiang+fpfh")
    raise ValueError(f"unknown baseline {name!r}; choose from {BASELINES}")


def baseline_inputs(name: str, ds, records_or_indices=None, progress: bool = True,
                    cfg: config.BaselineConfig | None = None):
    """``(X, kept_index, skipped)`` for baseline ``name`` on ``ds``, rows in ``ds.rectangles()`` order.

    ``chance`` and ``shape`` take the rectangles ``(N, 4, 2)`` (every rectangle
    kept); ``jiang``/``jiang+fpfh`` take :func:`jiang_features`.
    """
    if name in ("jiang", "jiang+fpfh"):
        return jiang_features(ds, records_or_indices, with_fpfh=name == "jiang+fpfh", progress=progress, cfg=cfg)
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; choose from {BASELINES}")
    recs, offsets, _ = _select(ds, records_or_indices)
    rects = [np.concatenate([r.pos, r.neg]).reshape(-1, 4, 2) for r in recs]
    rows = [o + np.arange(len(r)) for o, r in zip(offsets, rects)]
    X = np.concatenate(rects) if rects else np.zeros((0, 4, 2))
    return X, (np.concatenate(rows).astype(np.int64) if rows else np.zeros(0, np.int64)), 0
