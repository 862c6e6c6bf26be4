"""Grasp detection: Lenz's one-pass search and two-pass cascade (docs/method.md s.8).

Shao et al. detect a grasp as the candidate rectangle the trained network finds
most graspable, eq. (3): ``G* = argmax_G P(y = 1 | X(G))``, with candidates
from Lenz et al.'s exhaustive search:

1. *object region* (:func:`object_mask`): pixels whose colour differs from the
   object-free background image by ``sum |RGB - background| > 100``, ignoring
   a 100 px border; the largest connected blob is the object; its bounding box
   padded by 20 px is the search region. Without a background image the
   object is what stands above a fitted table surface in the depth image.
2. *candidates* (:func:`generate_candidates`): the region rotated through
   0:15:165 degrees; in the rotated frame, axis-aligned windows of height
   10:10:90 and width 10:10:90 px with width >= height on a 10 px stride; a
   window is kept when at least half of it lies on the object mask and its
   corners have valid data.
3. *scoring* (:class:`Evaluator`, :func:`detect`): every candidate's Lenz
   features go through the network; the argmax (eq. 3) is the detection.
   Lenz's crop keeps the window's aspect ratio, so a w x h window's features are zero outside
   the middle ~24 h / w of the 24 crop rows: :func:`window_margins` groups the windows by that
   block (:func:`window_blocks`) and makes features and the first layer's product on the block
   only (the same margins up to float32 rounding; 2,256 of 4,032 inputs a window on pcd0100).
   :func:`detect_many` searches one image with several evaluators (methods, detectors) at once,
   extracting the candidates' features up to the case-wise whitening once for all of them.
4. *cascade* (:func:`detect_cascade`): a small network (~50 units a layer)
   ranks all candidates, the full network rescores only its top ``keep``
   (Lenz's two-pass system).

Rectangles follow ``docs/architecture.md``: a candidate at angle ``theta``
has ``p1->p2`` along ``theta`` (the gripper's closing direction, length =
window width = opening) and ``p2->p3`` along the plates (window height), as
:func:`bnsae.rectangles.rects_from_params` writes them. In the rotated frame
the window's columns run along ``p1->p2`` and its rows along ``p2->p3``, which
is exactly the oriented crop of the feature code.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import cv2
import numpy as np
import torch
from scipy import ndimage
from scipy.special import expit

from . import config
from .config import SearchConfig, profile
from .features import CHANNELS, block_columns, crop_blocks, map_symmetric_inputs, map_window_blocks
from .rectangles import rects_from_params


# --------------------------------------------------------------------------- object region
def _largest_blob(mask: np.ndarray, frame: tuple | None = None) -> np.ndarray:
    """The largest 4-connected blob of ``mask``; with ``frame = (x0, y0, x1, y1)``
    blobs touching the frame's edge are passed over while another blob exists."""
    lab, n = ndimage.label(mask)
    if n == 0:
        return np.zeros_like(mask, dtype=bool)
    sizes = np.bincount(lab.ravel()).astype(np.int64)
    sizes[0] = 0
    if frame is not None:
        x0, y0, x1, y1 = frame
        edge = np.unique(np.concatenate([lab[y0, x0:x1], lab[y1 - 1, x0:x1], lab[y0:y1, x0], lab[y0:y1, x1 - 1]]))
        inner = sizes.copy()
        inner[edge] = 0
        if inner.max() > 0:
            sizes = inner
    return lab == int(sizes.argmax())


def table_surface(depth: np.ndarray, border: int = 0, degree: int = 4, iters: int = 10,
                  step: int = 3) -> np.ndarray:
    """Robust polynomial fit of the table in a depth image ``(H, W)`` -> fitted depth ``(H, W)``.

    A polynomial (degree 4) in pixel coordinates rather than a plane, because
    the ``d.tiff`` depth is *range*, which is not linear in the pixel grid even
    for a flat table (on the real sample a pinhole-plane model with a guessed
    focal length leaves ~15 mm rms on the table, a quadratic ~2.5 mm).
    Fitted by least squares on a subsampled grid inside ``border``, iterated
    keeping points within 2.5 robust sigmas, so that the object and whatever
    is not table (the backboard, the floor) drop out.

    Not :func:`bnsae.features.fit_table_surface` (a quadratic seeded on the image
    centre, for the features' ``remove_table_plane``): in its place the object mask
    from depth (images without a background) changes on 58 of the real sample's 61
    images and their candidates on 57 (paper profile), so the search keeps this fit.
    """
    H, W = depth.shape
    yy, xx = np.mgrid[border:H - border:step, border:W - border:step]
    d = depth[border:H - border:step, border:W - border:step].astype(np.float64).reshape(-1)

    def design(x, y):
        u, v = (x - W / 2) / W, (y - H / 2) / H
        return np.stack([u ** i * v ** (k - i) for k in range(degree + 1) for i in range(k + 1)], -1)

    A = design(xx, yy).reshape(len(d), -1)
    keep = d > 0
    coef = np.zeros(A.shape[1])
    for _ in range(iters):
        if keep.sum() < A.shape[1]:
            break
        coef, *_ = np.linalg.lstsq(A[keep], d[keep], rcond=None)
        r = d - A @ coef
        sig = 1.4826 * np.median(np.abs(r[keep] - np.median(r[keep]))) + 1e-4
        keep = (d > 0) & (np.abs(r) < 2.5 * sig)
    # the fitted polynomial on every pixel, separably: sum_j v^j sum_i c_ij u^i (the design's terms)
    C = np.zeros((degree + 1, degree + 1))
    C[[k - i for k in range(degree + 1) for i in range(k + 1)], [i for k in range(degree + 1) for i in range(k + 1)]] = coef
    u = (np.arange(W, dtype=np.float64) - W / 2) / W
    v = (np.arange(H, dtype=np.float64) - H / 2) / H
    powers = np.arange(degree + 1)
    return ((v[:, None] ** powers) @ C @ (u[:, None] ** powers).T).astype(np.float32)


def object_mask(rgb: np.ndarray, background: np.ndarray | None = None, depth: np.ndarray | None = None,
                cfg: SearchConfig | None = None, surface: np.ndarray | None = None):
    """Lenz's object region (docs/method.md s.8, step 1): ``(mask (H, W) bool, region (x0, y0, x1, y1))``.

    With ``background``: ``sum_c |rgb - background| > cfg.background_threshold``.
    Else with ``depth`` (metres, 0 = none): pixels at least
    ``cfg.depth_min_height_m`` closer to the camera than the fitted table
    surface (:func:`table_surface`). A ``cfg.border`` px frame is ignored, the
    largest connected blob (4-connectivity) is the object mask (from depth:
    the largest not cut by the border, if any, as the backboard and floor of
    the Cornell scenes also stand out from the table), and its
    bounding box padded by ``cfg.pad`` px (clipped to the image) is the search
    region; ``x1, y1`` are exclusive. With neither input, or no blob found,
    the mask is empty and the region is the image inside the border.
    ``surface``: the depth image's table surface when the caller has already fitted it
    (``table_surface(depth, border=cfg.border)``), so that it is not fitted twice.
    """
    cfg = cfg or profile().search
    H, W = rgb.shape[:2]
    if background is not None:
        diff = np.abs(rgb.astype(np.int32) - np.asarray(background).astype(np.int32)).sum(-1)
        raw = diff > cfg.background_threshold
    elif depth is not None:
        depth = np.asarray(depth, dtype=np.float32)
        if surface is None:
            surface = table_surface(depth, border=int(cfg.border))
        elif np.shape(surface) != depth.shape:
            raise ValueError(f"object_mask: surface of shape {np.shape(surface)} for a depth image of {depth.shape}")
        raw = (depth > 0) & (surface - depth > cfg.depth_min_height_m)
    else:
        raw = np.zeros((H, W), bool)
    b = int(cfg.border)
    inner = np.zeros((H, W), bool)
    inner[b:H - b, b:W - b] = True
    # depth only: what is cut by the border (backboard, floor) is passed over while another blob exists
    frame = (b, b, W - b, H - b) if background is None and depth is not None else None
    mask = _largest_blob(raw & inner, frame)
    return mask, search_region(mask, cfg.pad, default=(b, b, W - b, H - b))


def search_region(mask: np.ndarray, pad: int, default=None) -> tuple:
    """The search region of an object mask (docs/method.md s.8, step 1): its bounding box
    padded by ``pad`` px and clipped to the image, ``(x0, y0, x1, y1)`` with ``x1, y1``
    exclusive; ``default`` (the whole image if None) when the mask is empty."""
    H, W = mask.shape
    if not mask.any():
        return (0, 0, W, H) if default is None else tuple(default)
    ys, xs = np.nonzero(mask)
    p = int(pad)
    return (max(int(xs.min()) - p, 0), max(int(ys.min()) - p, 0),
            min(int(xs.max()) + p + 1, W), min(int(ys.max()) + p + 1, H))


# --------------------------------------------------------------------------- candidates
@dataclass
class Candidates:
    """Candidate windows of one image (:func:`search_windows`)."""
    rects: np.ndarray           # (K, 4, 2) image-coordinate vertices
    angle_deg: np.ndarray       # (K,) search angle
    width: np.ndarray           # (K,) window width (along p1->p2, the opening)
    height: np.ndarray          # (K,) window height (along p2->p3, the plates)
    coverage: np.ndarray        # (K,) fraction of the window on the object mask
    centre_st: np.ndarray       # (K, 2) window centre in the rotated frame (multiples of the stride)
    region: tuple               # (x0, y0, x1, y1)
    centre: tuple               # (cx, cy) image point about which the region was rotated


def _rotation_frame(region) -> tuple[float, float]:
    x0, y0, x1, y1 = region
    return (x0 + x1 - 1) / 2.0, (y0 + y1 - 1) / 2.0


def band_width(width: int, fraction: float) -> int:
    """Width (px, even, >= 2) of a window's middle band: the central ``fraction`` of its opening."""
    return max(2, int(round(width * fraction / 2.0)) * 2)


def _box_means(integ: np.ndarray, i0: np.ndarray, j0: np.ndarray, h: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Mean of the rasterised mask over every box of size ``h[k] x w[k]`` with first row
    ``i0[k, a]`` and first column ``j0[k, b]`` -> ``(K, A, B)``, from the integral image ``integ``."""
    I0, J0 = i0[:, :, None], j0[:, None, :]
    I1, J1 = I0 + h[:, None, None], J0 + w[:, None, None]
    return (integ[I1, J1] - integ[I0, J1] - integ[I1, J0] + integ[I0, J0]) / (w * h).astype(np.float64)[:, None, None]


def search_windows(obj_mask: np.ndarray, valid: np.ndarray | None = None, cfg: SearchConfig | None = None,
                   region=None) -> Candidates:
    """Lenz's candidate windows with their search parameters (docs/method.md s.8, step 2).

    For each angle ``a`` in ``cfg.angles_deg`` the mask is resampled into the
    frame rotated by ``a`` about the region centre (``cv2.warpAffine``,
    bilinear, so coverage is fractional at the edges), one integral image then
    gives the object coverage of every ``width x height`` window at every
    stride position at once. Window centres lie on the ``cfg.stride`` grid of
    the rotated frame (offsets ``k * stride`` from the region centre). A window
    is kept when the object lies where a grasp needs it and its four corners
    lie inside ``region`` with ``valid`` (e.g. ``depth > 0``) at each corner.
    Where the object must lie is ``cfg.candidate_rule``:

    * ``"band"`` (default): the object covers at least ``cfg.min_band_fraction``
      of the window's *middle band*, the central ``cfg.band_fraction`` of the
      opening (between the plates) over the plates' whole length. The plates
      may stand on the table: a grasp straddles a thin object, so most of its
      window is off it (a toothbrush under a 40 px opening fills a quarter).
    * ``"coverage"``: Lenz's rule, at least ``cfg.min_object_fraction`` of the
      whole window on the object.

    ``region`` defaults to :func:`search_region` (the mask's bounding box padded by
    ``cfg.pad``; the whole image for an empty mask).
    """
    cfg = cfg or profile().search
    obj_mask = np.asarray(obj_mask, dtype=bool)
    H, W = obj_mask.shape
    if region is None:
        region = search_region(obj_mask, cfg.pad)
    x0, y0, x1, y1 = (int(v) for v in region)
    cx, cy = _rotation_frame((x0, y0, x1, y1))
    sizes = [(w, h) for h in cfg.heights for w in cfg.widths if w >= h]
    stride = int(cfg.stride)
    if cfg.candidate_rule not in ("band", "coverage"):
        raise ValueError(f"SearchConfig.candidate_rule must be 'band' or 'coverage', not {cfg.candidate_rule!r}")
    band = cfg.candidate_rule == "band"
    empty = Candidates(np.zeros((0, 4, 2)), *(np.zeros(0) for _ in range(4)), np.zeros((0, 2)),
                       (x0, y0, x1, y1), (cx, cy))
    if not sizes or not obj_mask[y0:y1, x0:x1].any():
        return empty

    # centre offsets k*stride reaching the region's half-diagonal; raster margin for the largest window
    R = int(np.ceil(np.hypot(x1 - x0, y1 - y0) / 2 / stride)) * stride
    half = int(np.ceil(max(max(w, h) for w, h in sizes) / 2)) + 1
    S = R + half                                          # raster is (2S, 2S), pixel (i, j) at s = j + .5 - S
    ks = np.arange(-R, R + 1, stride)                     # (G,)
    m = obj_mask.astype(np.float32)

    # every size at once: window (size k, row t, column s) has first row i0[k, t] and first column j0[k, s]
    sw = np.array([w for w, _ in sizes], dtype=np.int64)
    sh = np.array([h for _, h in sizes], dtype=np.int64)
    i0 = ks[None, :] - (sh // 2)[:, None] + S                                  # (Z, G)
    j0 = ks[None, :] - (sw // 2)[:, None] + S
    if band:
        bw = np.array([band_width(w, cfg.band_fraction) for w in sw], dtype=np.int64)
        jb = ks[None, :] - (bw // 2)[:, None] + S
    out_a, out_s, out_t, out_w, out_h, out_c = [], [], [], [], [], []
    for a in cfg.angles_deg:
        th = np.deg2rad(a)
        c, s = np.cos(th), np.sin(th)
        # inverse map: raster (j, i) -> image (x, y) = centre + s_*e1 + t_*e2, e1 = (c, s), e2 = (-s, c)
        M = np.array([[c, -s, cx + (0.5 - S) * (c - s)],
                      [s, c, cy + (0.5 - S) * (s + c)]], dtype=np.float64)
        rot = cv2.warpAffine(m, M, (2 * S, 2 * S), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        integ = cv2.integral(rot, sdepth=cv2.CV_64F)     # (2S+1, 2S+1), integ[i, j] = sum rot[:i, :j]
        cov = _box_means(integ, i0, j0, sh, sw)                                  # (Z, G, G) rows t, cols s
        if band:
            keep = _box_means(integ, i0, jb, sh, bw) >= cfg.min_band_fraction
        else:
            keep = cov >= cfg.min_object_fraction
        zi, ti, si = np.nonzero(keep)                                            # size, then row, then column
        if len(ti) == 0:
            continue
        out_a.append(np.full(len(ti), a, dtype=np.float64))
        out_s.append(ks[si].astype(np.float64))
        out_t.append(ks[ti].astype(np.float64))
        out_w.append(sw[zi].astype(np.float64))
        out_h.append(sh[zi].astype(np.float64))
        out_c.append(cov[zi, ti, si])
    if not out_a:
        return empty
    a, sc, tc, w, h, cov = (np.concatenate(v) for v in (out_a, out_s, out_t, out_w, out_h, out_c))
    th = np.deg2rad(a)
    # window centre (s, t) in the rotated frame -> image; with even sizes the window spans
    # [s - w/2, s + w/2) exactly as the integral-image box above
    ccx = cx + sc * np.cos(th) - tc * np.sin(th)
    ccy = cy + sc * np.sin(th) + tc * np.cos(th)
    rects = rects_from_params(ccx, ccy, th, w, h)                           # (K, 4, 2)

    xs, ys = rects[..., 0], rects[..., 1]
    ok = ((xs >= x0 - 0.5) & (xs <= x1 - 0.5) & (ys >= y0 - 0.5) & (ys <= y1 - 0.5)).all(1)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        xi = np.clip(np.rint(xs).astype(int), 0, W - 1)
        yi = np.clip(np.rint(ys).astype(int), 0, H - 1)
        ok &= valid[yi, xi].all(1)
    return Candidates(rects[ok], a[ok], w[ok], h[ok], cov[ok], np.stack([sc[ok], tc[ok]], -1),
                      (x0, y0, x1, y1), (cx, cy))


def generate_candidates(obj_mask: np.ndarray, valid: np.ndarray | None = None, cfg: SearchConfig | None = None,
                        region=None) -> np.ndarray:
    """Lenz's candidate rectangles ``(K, 4, 2)`` for one image (see :func:`search_windows`)."""
    return search_windows(obj_mask, valid, cfg, region).rects


# --------------------------------------------------------------------------- scoring
class Scorer(Protocol):
    def score(self, rgb: np.ndarray, depth: np.ndarray | None, rects: np.ndarray) -> np.ndarray: ...


def _as_score_fn(scorer: Scorer | Callable) -> Callable:
    """An :class:`Evaluator`-like object (``.score``) or a plain ``f(rgb, depth, rects)``."""
    if hasattr(scorer, "score"):
        return scorer.score
    if callable(scorer):
        return scorer
    raise TypeError(f"need an object with .score(rgb, depth, rects) or a callable, not {type(scorer).__name__}")


class Evaluator:
    """A trained rectangle evaluator: whitening + network + feature settings.

    ``margin(rgb, depth, rects)`` is the network's log-odds of graspable for
    every rectangle ``G`` (the logit margin ``z1 - z0``, float64), the quantity
    the search ranks on; ``score(...)`` is ``P(y = 1 | X(G)) = sigm(margin)``
    of eq. (3). Both use Lenz features whitened with the training set's statistics
    (:func:`window_margins`: the columns of each window's crop block, in chunks of at most
    ``batch`` rectangles), without gradients. A fine-tuned network gives hundreds of windows
    a float32 probability of exactly 1.0; their margins still differ.

    :meth:`from_estimator` builds one from a fitted
    :class:`bnsae.estimators.NetworkEstimator` (its whitener, network and feature settings).
    """

    def __init__(self, whitener, model, feature_cfg=None, device=None, batch: int | None = None):
        self.whitener = whitener
        self.model = model
        self.feature_cfg = feature_cfg
        self.device = device
        self.batch = batch

    @classmethod
    def from_estimator(cls, estimator, device=None, batch: int | None = None) -> "Evaluator":
        """The evaluator of a fitted :class:`bnsae.estimators.NetworkEstimator` (``whitener_``,
        ``model_``, ``feature_cfg_``); ``device`` defaults to the estimator's."""
        return cls(estimator.whitener_, estimator.model_, estimator.feature_cfg_,
                   device=estimator.device if device is None else device, batch=batch)

    def margin(self, rgb: np.ndarray, depth: np.ndarray | None, rects: np.ndarray, points=None) -> np.ndarray:
        return window_margins([self], rgb, depth, rects, points)[0]

    def symmetric_margin(self, rgb: np.ndarray, depth: np.ndarray | None, rects: np.ndarray,
                         points=None) -> np.ndarray:
        """The mean logit margin over each rectangle's patch and its three symmetries
        (:data:`bnsae.features.PATCH_SYMMETRIES`: mirrored left-right, top-bottom, half-turned),
        computed from one feature extraction -> ``(K,)`` float64. The search-trained evaluator
        is taught all four as the same grasp; the search reranks its best windows on this.
        Chunks of at most ``batch`` windows are scored where their views are made
        (:func:`bnsae.features.map_symmetric_inputs`, split over the feature worker threads)."""
        rects = np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2)
        fcfg = self.feature_cfg or profile().features
        dev = self.device or config.device()
        batch = int(self.batch or profile().search.batch)
        out = np.zeros(len(rects), dtype=np.float64)
        if hasattr(self.model, "eval"):
            self.model.eval()

        def consume(a, b, x):                                  # x (4B, 4032): one pass for all four views
            with torch.no_grad():
                out[a:b] = self.model.decision_function(x).reshape(4, -1).mean(0).cpu().numpy()
        map_symmetric_inputs(rgb, depth, rects, self.whitener, consume, fcfg, dev, points=points, chunk=batch)
        return out

    def score(self, rgb: np.ndarray, depth: np.ndarray | None, rects: np.ndarray, points=None) -> np.ndarray:
        return expit(self.margin(rgb, depth, rects, points))

    __call__ = score


def _rank_fn(scorer) -> Callable:
    """What the search ranks on: ``scorer.margin`` where it exists (no saturation), else
    the scorer's own output (an :class:`Evaluator`-like ``.score`` or a callable)."""
    if hasattr(scorer, "margin"):
        return scorer.margin
    return _as_score_fn(scorer)


# --------------------------------------------------------------------------- detection
@dataclass
class Detection:
    """Result of :func:`detect` / :func:`detect_cascade` for one image."""
    top: np.ndarray | None      # (4, 2) the detected grasp, eq. (3); None without candidates
    rects: np.ndarray           # (K, 4, 2) ranked best first
    scores: np.ndarray          # (K,) P(graspable) (or the scorer's output) in rank order
    region: tuple               # (x0, y0, x1, y1) search region
    mask: np.ndarray            # (H, W) bool object mask
    n_candidates: int = 0       # candidates generated (the cascade keeps fewer in ``rects``)
    seconds: dict = field(default_factory=dict)   # time of each stage
    margins: np.ndarray | None = None             # (K,) logit margins (Evaluator) or the scorer's output
    ranked_on: np.ndarray | None = None           # (K,) what was ranked on (margins, smoothed per SearchConfig.smooth)


def _centre_distance(rects: np.ndarray, mask: np.ndarray, region) -> np.ndarray:
    """Distance (px) of each window's centre to the object mask's centroid (region centre
    if the mask is empty): the search's tie-break."""
    if mask is not None and mask.any():
        ys, xs = np.nonzero(mask)
        c = np.array([xs.mean(), ys.mean()])
    else:
        x0, y0, x1, y1 = region
        c = np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0])
    return np.hypot(*(np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2).mean(1) - c).T)


def _rank(values: np.ndarray, tiebreak: np.ndarray | None = None) -> np.ndarray:
    """Indices best first: by ``values`` descending, equal values by ``tiebreak`` ascending
    (e.g. :func:`_centre_distance`), then by candidate order."""
    values = np.asarray(values, dtype=np.float64)
    tb = np.zeros(len(values)) if tiebreak is None else np.asarray(tiebreak, dtype=np.float64)
    return np.lexsort((np.arange(len(values)), tb, -values))


def _ranked_scores(scorer, rgb, depth, rects):
    """``(rank_values, scores)``: margins and P = sigm(margin) for a margin scorer, else the
    scorer's output twice."""
    if len(rects) == 0:
        return np.zeros(0), np.zeros(0)
    vals = np.asarray(_rank_fn(scorer)(rgb, depth, rects), dtype=np.float64)
    return vals, (expit(vals) if hasattr(scorer, "margin") else vals)


def smooth_over_positions(cand: Candidates, values: np.ndarray, stride: int, along: str = "both") -> np.ndarray:
    """Each window's value averaged with those of its neighbours one stride away in the rotated
    frame (same angle and size; as many as exist) -> ``(K,)``: ``along="both"`` the 3x3 block of
    centres, ``along="plates"`` only the two neighbours along the plates (``p2->p3``), where a
    shift keeps the object between the plates.

    Vectorised: windows are laid on a ``(groups, G, G)`` grid of (angle, width, height) x
    centre offsets and box-filtered with :func:`scipy.ndimage.uniform_filter`, values and
    presence separately, so that missing neighbours are left out of the mean."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 0:
        return values.copy()
    st = np.rint(np.asarray(cand.centre_st) / stride).astype(np.int64)
    st -= st.min(0)
    G = int(st.max()) + 1
    code = np.zeros(len(values), dtype=np.int64)
    for v in (cand.angle_deg, cand.width, cand.height):            # (angle, width, height) -> one integer
        u, inv = np.unique(np.asarray(v), return_inverse=True)
        code = code * len(u) + inv.reshape(-1)
    _, grp = np.unique(code, return_inverse=True)
    grp = grp.reshape(-1)
    vol = np.zeros((int(grp.max()) + 1, G + 2, G + 2))
    have = np.zeros_like(vol)
    vol[grp, st[:, 1] + 1, st[:, 0] + 1] = values
    have[grp, st[:, 1] + 1, st[:, 0] + 1] = 1.0
    size = (1, 3, 3) if along == "both" else (1, 3, 1)          # axes: group, t (plates), s (closing)
    num = ndimage.uniform_filter(vol, size=size, mode="constant")
    den = ndimage.uniform_filter(have, size=size, mode="constant")
    i = (grp, st[:, 1] + 1, st[:, 0] + 1)
    return num[i] / np.maximum(den[i], 1e-12)


def rerank_by_symmetries(evaluator, rgb, depth, rects, order, top: int, key=None, tiebreak=None):
    """The ``top`` best windows of ``order`` rescored by ``evaluator.symmetric_margin`` (the
    mean margin over the patch, its two mirrors and its half turn) and ranked on that; the
    rest keep their place behind them -> the new order. ``key`` (if given) gets the mean
    written in for the reranked windows; ``tiebreak`` orders equal means."""
    top_i = np.asarray(order[:top])
    mean = np.asarray(evaluator.symmetric_margin(rgb, depth, np.asarray(rects, dtype=np.float64)
                                                 .reshape(-1, 4, 2)[top_i]), dtype=np.float64)
    if key is not None:
        key[top_i] = mean
    tb = None if tiebreak is None else np.asarray(tiebreak)[top_i]
    return np.concatenate([top_i[_rank(mean, tb)], np.asarray(order[top:])])


def _prepare(rgb, depth, cfg, background):
    t0 = time.perf_counter()
    mask, region = object_mask(rgb, background=background, depth=depth, cfg=cfg)
    t1 = time.perf_counter()
    valid = None if depth is None else np.asarray(depth) > 0
    cand = search_windows(mask, valid, cfg, region)
    t2 = time.perf_counter()
    return mask, region, cand, {"mask": t1 - t0, "candidates": t2 - t1}


def detect(rgb: np.ndarray, depth: np.ndarray | None, evaluator, cfg: SearchConfig | None = None,
           background: np.ndarray | None = None, rects: np.ndarray | None = None) -> Detection:
    """Lenz's one-pass search: every candidate scored, ``G* = argmax P(y=1|X)`` (eq. 3).

    ``evaluator`` is an :class:`Evaluator` (ranked by its logit margin, which
    does not saturate) or any ``f(rgb, depth, rects) -> (K,)`` (ranked by its
    output). With ``cfg.smooth == "position"`` the ranked value is the margin
    averaged over the window's stride neighbours (:func:`smooth_over_positions`);
    then the best ``cfg.rerank_top`` are rescored by their mean margin over the patch and
    its symmetries (:func:`rerank_by_symmetries`; ``ranked_on`` holds that mean for them).
    Equal values are ordered by the window centre's distance to the object's
    centroid, never by candidate order alone. ``rects``: score these candidates
    instead of generating them (no smoothing: they have no search grid).
    """
    cfg = _check_smooth(cfg or profile().search)
    cand = None
    if rects is None:
        mask, region, cand, secs = _prepare(rgb, depth, cfg, background)
        rects = cand.rects
    else:
        mask, region = object_mask(rgb, background=background, depth=depth, cfg=cfg)
        rects, secs = np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2), {}
    t = time.perf_counter()
    vals, scores = _ranked_scores(evaluator, rgb, depth, rects)
    secs["score"] = time.perf_counter() - t
    return _ranked_detection(evaluator, rgb, depth, cfg, cand, rects, mask, region, vals, scores, secs)


def _check_smooth(cfg: SearchConfig) -> SearchConfig:
    if cfg.smooth not in ("position", "plates", "none"):
        raise ValueError(f"SearchConfig.smooth must be 'position', 'plates' or 'none', not {cfg.smooth!r}")
    return cfg


def _ranked_detection(evaluator, rgb, depth, cfg, cand, rects, mask, region, vals, scores, secs) -> Detection:
    """:func:`detect`'s ranking of scored candidates: smoothing over positions, the
    centre-distance tie-break, the rerank by symmetries."""
    key = vals
    if cand is not None and cfg.smooth != "none":
        key = smooth_over_positions(cand, vals, cfg.stride, "both" if cfg.smooth == "position" else "plates")
    dist = _centre_distance(rects, mask, region)
    order = _rank(key, dist)
    if cfg.rerank_top > 0 and hasattr(evaluator, "symmetric_margin") and len(rects):
        t = time.perf_counter()
        key = key.copy()
        order = rerank_by_symmetries(evaluator, rgb, depth, rects, order, cfg.rerank_top, key, dist)
        secs["rerank"] = time.perf_counter() - t
    return Detection(top=rects[order[0]] if len(rects) else None, rects=rects[order], scores=scores[order],
                     region=region, mask=mask, n_candidates=len(rects), seconds=secs, margins=vals[order],
                     ranked_on=key[order])


def _shares_features(evaluators) -> bool:
    """Whether ``evaluators`` are :class:`Evaluator` s with one feature setting, device and batch
    (then their margins can come from one feature extraction)."""
    if not all(isinstance(e, Evaluator) for e in evaluators):
        return False
    first = evaluators[0]
    return all((e.feature_cfg or profile().features) == (first.feature_cfg or profile().features)
               and str(e.device) == str(first.device) and e.batch == first.batch for e in evaluators)


def shared_margins(evaluators, rgb: np.ndarray, depth: np.ndarray | None, rects: np.ndarray) -> list[np.ndarray]:
    """Each :class:`Evaluator`'s logit margins of ``rects`` on one image (what
    :meth:`Evaluator.margin` returns, bit for bit), from one feature extraction
    (:func:`window_margins`). The evaluators must share their feature settings, device and
    batch (:func:`detect_many` checks)."""
    return window_margins(list(evaluators), rgb, depth, rects)


def window_blocks(rects: np.ndarray, fcfg) -> np.ndarray:
    """The crop block ``(i0, i1, j0, j1)`` (n, 4) outside which each window's network input is
    zero: :func:`bnsae.features.crop_blocks` for the ``default`` preset without oversampling
    (its ``inside`` mask is exactly the keep-aspect crop's rectangle), the whole crop otherwise
    (the ``lenz`` preset's soft masks, oversampled crops) and for degenerate windows."""
    S = int(fcfg.size)
    n = len(rects)
    if fcfg.preset != "default" or int(fcfg.oversample) > 1 or n == 0:
        return np.tile(np.array([0, S, 0, S], dtype=np.int64), (n, 1))
    b = crop_blocks(rects, S)
    empty = (b[:, 1] <= b[:, 0]) | (b[:, 3] <= b[:, 2])
    b[empty] = (0, S, 0, S)
    return b


def _block_scorer(model, cols: np.ndarray, n_inputs: int):
    """``f(x_block) -> (n,)`` float64 logit margins of ``model`` for network inputs given only on
    the columns ``cols`` (the rest zero): :meth:`bnsae.models.EvaluationModel.block_decision_function`
    (~56% of the first layer's multiply-adds on the paper search's windows), or
    :meth:`~bnsae.models.EvaluationModel.decision_function` for the whole crop."""
    if len(cols) == n_inputs:
        return model.decision_function
    idx = torch.as_tensor(cols)
    return lambda xb: model.block_decision_function(xb, idx, n_inputs)


SMALL_BLOCK = 64        # windows of a block with fewer are scored with the smallest larger block holding it


def _merge_small_blocks(blocks: np.ndarray, size: int, small: int = SMALL_BLOCK) -> np.ndarray:
    """``blocks`` (n, 4) with each block of fewer than ``small`` windows replaced by the smallest
    block of at least ``small`` windows (or the whole crop) that holds it: a window's input is zero
    outside its own block, so a larger block gives the same margins, and a chunk costs ~3 ms of
    fixed work (one CPU thread) whatever its size."""
    keys, inv, counts = np.unique(blocks, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    big = keys[counts >= small]
    full = np.array([0, size, 0, size], dtype=blocks.dtype)
    big = np.concatenate([big, full[None]]) if not (big == full).all(1).any() else big
    area = (big[:, 1] - big[:, 0]) * (big[:, 3] - big[:, 2])
    out = keys.copy()
    for k in np.nonzero(counts < small)[0]:
        i0, i1, j0, j1 = keys[k]
        holds = (big[:, 0] <= i0) & (big[:, 1] >= i1) & (big[:, 2] <= j0) & (big[:, 3] >= j1)
        out[k] = big[holds][np.argmin(area[holds])]
    return out[inv]


def window_margins(evaluators, rgb: np.ndarray, depth: np.ndarray | None, rects: np.ndarray,
                   points=None) -> list[np.ndarray]:
    """The logit margins (K,) float64 of ``rects`` on one image under each :class:`Evaluator`
    of ``evaluators`` (sharing feature settings, device and batch), eq. (3)'s ranked quantity.

    The windows are grouped by their crop block (:func:`window_blocks`: a search window's Lenz
    features are zero in the keep-aspect crop's padding rows) and scored chunk by chunk where the
    chunk's features are made (:func:`bnsae.features.map_window_blocks`, in parallel over the
    feature worker threads): Lenz steps 1-7 once for all evaluators, then each evaluator's
    training-set whitening (steps 8-9) of the block's columns only and its network on them
    (:func:`_block_scorer`). The same margins as the network on the dense input up to float32
    rounding; chunks of at most ``batch`` windows."""
    first = evaluators[0]
    fcfg = first.feature_cfg or profile().features
    dev = first.device or config.device()
    batch = int(first.batch or profile().search.batch)
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2)
    outs = [np.zeros(len(rects), dtype=np.float64) for _ in evaluators]
    if len(rects) == 0:
        return outs
    for e in evaluators:
        if hasattr(e.model, "eval"):
            e.model.eval()
    S = int(fcfg.size)
    D = len(CHANNELS) * S * S
    blocks = _merge_small_blocks(window_blocks(rects, fcfg), S)
    code = ((blocks[:, 0] * (S + 1) + blocks[:, 1]) * (S + 1) + blocks[:, 2]) * (S + 1) + blocks[:, 3]
    order = np.argsort(code, kind="stable")                  # windows of one block together, in their order
    scorers = {}
    for key in np.unique(blocks[order], axis=0):
        cols = block_columns(key, S)
        scorers[tuple(int(v) for v in key)] = [_block_scorer(e.model, cols, D) for e in evaluators]

    def consume(a, b, blk, inputs):
        with torch.no_grad():
            for f, x, o in zip(scorers[blk], inputs, outs):
                o[order[a:b]] = f(x).cpu().numpy()

    map_window_blocks(rgb, depth, rects[order], blocks[order], [e.whitener for e in evaluators], consume, fcfg, dev,
                      points=points, chunk=min(batch, 1024))
    return outs


def detect_many(rgb: np.ndarray, depth: np.ndarray | None, evaluators, cfg: SearchConfig | None = None,
                background: np.ndarray | None = None) -> list[Detection]:
    """:func:`detect` of one image by each of ``evaluators``: the same detections as
    ``[detect(rgb, depth, e, cfg, background) for e in evaluators]``, with the object mask, the
    candidates and their features through the case-wise whitening computed once
    (:func:`shared_margins`) where the evaluators share feature settings, device and batch
    (else each searches alone). Each detection's ``seconds["score"]`` is the shared scoring time
    divided among them."""
    evaluators = list(evaluators)
    if not evaluators:
        return []
    cfg = _check_smooth(cfg or profile().search)
    if len(evaluators) == 1 or not _shares_features(evaluators):
        return [detect(rgb, depth, e, cfg, background=background) for e in evaluators]
    mask, region, cand, secs = _prepare(rgb, depth, cfg, background)
    rects = cand.rects
    t = time.perf_counter()
    margins = shared_margins(evaluators, rgb, depth, rects) if len(rects) else [np.zeros(0)] * len(evaluators)
    share = (time.perf_counter() - t) / len(evaluators)
    return [_ranked_detection(e, rgb, depth, cfg, cand, rects, mask, region, v, expit(v),
                              {**secs, "score": share})
            for e, v in zip(evaluators, margins)]


def detect_cascade(rgb: np.ndarray, depth: np.ndarray | None, small_evaluator, full_evaluator,
                   cfg: SearchConfig | None = None, keep: int | None = None,
                   background: np.ndarray | None = None) -> Detection:
    """Lenz's two-pass cascade: the small network ranks every candidate, the full
    network rescores its top ``keep`` (default ``cfg.cascade_keep``) and the
    argmax of the full network's scores is the detection (eq. 3).

    Both passes rank on margins with the centre-distance tie-break, without
    position smoothing (the rescored subset has no full neighbourhoods). ``rects``/``scores`` hold only the rescored candidates, ranked
    by the full network. The kept candidates are rescored in their original
    order, so with ``keep >= K`` the result equals :func:`detect` with
    ``full_evaluator``.
    """
    cfg = cfg or profile().search
    keep = int(cfg.cascade_keep if keep is None else keep)
    mask, region, cand, secs = _prepare(rgb, depth, cfg, background)
    rects = cand.rects
    if len(rects) == 0:
        return Detection(None, rects, np.zeros(0), region, mask, 0, secs, np.zeros(0), np.zeros(0))
    dist = _centre_distance(rects, mask, region)
    t = time.perf_counter()
    first, _ = _ranked_scores(small_evaluator, rgb, depth, rects)
    kept = np.sort(_rank(first, dist)[:keep])
    t2 = time.perf_counter()
    vals, scores = _ranked_scores(full_evaluator, rgb, depth, rects[kept])
    secs["score_small"], secs["score_full"] = t2 - t, time.perf_counter() - t2
    secs["score"] = secs["score_small"] + secs["score_full"]
    order = _rank(vals, dist[kept])
    return Detection(top=rects[kept[order[0]]], rects=rects[kept[order]], scores=scores[order],
                     region=region, mask=mask, n_candidates=len(rects), seconds=secs, margins=vals[order],
                     ranked_on=vals[order])


# --------------------------------------------------------------------------- heat map
def score_heatmap(rects: np.ndarray, scores: np.ndarray, shape=(480, 640), spread: int = 0) -> np.ndarray:
    """Per-pixel maximum score of the candidates centred there (over angles and sizes).

    ``(H, W)`` float32, NaN where no candidate is centred. ``spread > 0``
    takes the maximum over a ``(2 spread + 1)`` square instead (candidate
    centres lie ``stride`` px apart, so ``spread = stride // 2`` fills the
    region for display).
    """
    H, W = shape
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2)
    heat = np.full(H * W, -np.inf)
    if len(rects):
        c = rects.mean(1)
        xi, yi = np.rint(c[:, 0]).astype(int), np.rint(c[:, 1]).astype(int)
        inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
        np.maximum.at(heat, yi[inside] * W + xi[inside], np.asarray(scores, dtype=np.float64)[inside])
    heat = heat.reshape(H, W)
    if spread > 0:
        heat = ndimage.maximum_filter(heat, size=2 * int(spread) + 1, mode="constant", cval=-np.inf)
    heat[~np.isfinite(heat)] = np.nan
    return heat.astype(np.float32)
