"""Calibration of a Cornell-format root against another: the synthetic twin beside the real sample.

The same statistics are measured on both roots and set side by side, one row
per statistic, with the gap, a tolerance and a pass/fail (docs/twin.md records
the design and the measured table). Each row is keyed by a short identifier
(column ``id``, e.g. ``pos_plates_on``, ``hole_fraction``, ``feature_D_pos_std``,
``accuracy_sae+bnsae``); :data:`ROWS` gives each fixed row's group, the sentence shown
for it (column ``statistic``) and its tolerance, :func:`row` every row's.
:func:`print_table` prints the table of two roots:

* **rectangles** (docs/method.md s.2 conventions, :func:`bnsae.data.cornell.rect_params`):
  positives and negatives per image; medians of the opening ``w = |p1 p2|``,
  the plate length ``h = |p2 p3|`` and the aspect ``w / h`` of positives and
  negatives; the concentration of their angles (mean resultant length of
  ``2 theta``: 0 = every orientation equally often, 1 = one orientation); the
  overlap of the positives' and negatives' aspect distributions (histogram
  intersection on ``log(w / h)``; 1 = same distribution, 0 = disjoint); the
  spacing of an image's positives (:func:`positive_spacing`: the distance from
  each positive's centre to the nearest other positive's centre of its image,
  median, and the share closer than ``NEAR_PX``: annotators do not draw the
  same grasp twice); the median row and column of the rectangles' centres (where
  the objects lie in the image, ``CENTRE_PX``); where a rectangle's parts lie on the object as detection
  finds it from the background image (:func:`part_coverage`, on the depth
  sample's images): the share of positives whose plates lie mostly on it and
  of negatives whose middle lies off it, and the first share again at the
  reference's object mix (:func:`mix_matched_share`: per object name both roots
  hold, weighted by the reference's positives; a 61-image sample's mix of
  objects is not Cornell's, and this share differs most between objects);
* **depth** (on a seeded sample of images): object size in pixels (Lenz's
  object region from depth, :func:`bnsae.detection.object_mask`, on the images
  where it lies on the object: :func:`depth_object_size`), the object's
  size as detection finds it from the background image, and the share of
  images whose depth mask lies mostly off that object, the table's
  residual rms after a robust polynomial fit (:func:`bnsae.detection.table_surface`),
  the pixel-to-pixel noise on the table, the table's range gradient under each
  image's positives (:func:`_table_gradient`), the share of pixels whose depth is
  exactly linear along the row (the signature of inpainted holes in tiff-only
  mirrors), the share of depth jumps above 2 cm (edge artefacts) and the
  share of pixels without depth (holes left open);
* **colour**: the table's colour, from the object-free background images the
  root's images name (``backgrounds/``): per background the median Y, U and V
  (Lenz's YUV, the colour features' units) over the inner frame, then the
  median over backgrounds; the distance in (U, V) between the object's median
  colour and the table's under it; and the colour fringe on the object's
  luminance edges (:func:`edge_fringe`: the false colour of a demosaiced camera);
* **features**: per channel of Lenz's 7 (docs/method.md s.3, after the case-wise
  depth whitening, inside the binarised mask) and per class, the mean (as a gap
  in units of the reference's standard deviation) and the standard deviation;
* **recognition** by the image-wise k-fold protocol
  (:func:`bnsae.experiments.recognition.cross_validation`): chance, shape only,
  logistic regression on the 4032 whitened features (as
  ``benchmarks/features.py`` measures the table-plane option), the hand-crafted
  baselines (Jiang-style features with a linear SVM, Table I's row) and the network
  variants the profile's :class:`~bnsae.config.CalibrationConfig` names
  (:func:`bnsae.config.calibration`). Accuracy grows with the training images,
  so the twin's rows are measured at the reference's size
  (:func:`size_matched_recognition`: seeded samples of about as many images as
  the real sample has, whole objects, averaged), not on all 885 images; the real
  sample's rows are averaged over ``CalibrationConfig.fold_seeds`` fold assignments.

Features follow the profile's :class:`~bnsae.config.FeatureConfig`, whatever
its preset: calibration never fixes its own.
"""
from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from sklearn.linear_model import LogisticRegression

from .. import cache, config
from ..config import CHANNELS
from ..data.cornell import CornellDataset, content_sha256, load_dataset, rect_params, root_fingerprint
from ..data.splits import group_column, kfold_indices
from ..detection import object_mask, table_surface
from ..features import dataset_features, prepare_inputs, rgb_to_yuv
from ..rectangles import rect_points
from ..training import data_fingerprint
from .recognition import Study, cross_validation, fill_cross_validation

JUMP_M = 0.02                  # a depth step above 2 cm between neighbours counts as an edge artefact
LINEAR_TOL_M = 2e-6            # |second difference| below this: the pixel is on an exactly linear run
DEPTH_MASK_ON = 0.2            # a depth object mask with less of it on the background-image object misses it
TABLE_BAND_M = 0.01            # table pixels: within 1 cm of the fitted table surface, off the object
BORDER = 100                   # Lenz's 100 px frame, ignored for the depth statistics
_SEARCH = dataclasses.replace(config.SearchConfig(), border=BORDER)   # object_mask's settings here


@dataclass(frozen=True)
class Tolerance:
    """``relative``: |a - b| <= value * |b|; ``absolute``: |a - b| <= value (in the row's units)."""
    kind: str
    value: float

    def passes(self, a: float, b: float) -> bool:
        if not (np.isfinite(a) and np.isfinite(b)):
            return False
        gap = abs(a - b)
        return bool(gap <= self.value * abs(b) + 1e-12) if self.kind == "relative" else bool(gap <= self.value + 1e-12)

    def __str__(self) -> str:
        return f"±{100 * self.value:.0f}%" if self.kind == "relative" else f"±{self.value:g}"


REL15, REL20, REL30, REL50 = (Tolerance("relative", v) for v in (0.15, 0.20, 0.30, 0.50))
POINTS3 = Tolerance("absolute", 3.0)
CENTRE_PX = Tolerance("absolute", 20.0)      # where rectangles lie in the image: within 20 px (a plate's length)


ABS05, ABS015 = Tolerance("absolute", 0.05), Tolerance("absolute", 0.15)
FEATURE_MEAN_GAP = Tolerance("absolute", 0.5)   # a feature mean within half the reference's std of it
NEAR_PX = 10.0          # two positives' centres closer than this count as the same grasp drawn twice


@dataclass(frozen=True)
class Row:
    """One calibration row: its group, the sentence shown for it and its tolerance
    (recognition within 3 points and size and aspect medians within 15%, as the calibration's
    brief asks; the rest are this module's choices, docs/twin.md)."""
    group: str
    statistic: str
    tolerance: Tolerance


def _rows(group: str, tolerance: Tolerance, **sentences) -> dict:
    return {k: Row(group, v, tolerance) for k, v in sentences.items()}


ROWS: dict[str, Row] = {          # the fixed rows by id, in the table's order within a group
    **_rows("rectangles", REL20, pos_per_image="positives per image", neg_per_image="negatives per image"),
    **{f"{who}_{k}": Row("rectangles", f"{name} {text}", tol)
       for who, name in (("pos", "positive"), ("neg", "negative"))
       for k, text, tol in (("width", "width (opening, px) median", REL15),
                            ("height", "height (plates, px) median", REL15),
                            ("aspect", "aspect w/h median", REL15),
                            ("angle_conc", "angle concentration", ABS015))},
    **_rows("rectangles", ABS015, aspect_overlap="aspect overlap of positives and negatives"),
    **_rows("rectangles", REL15, pos_spacing="positive spacing (px, to the nearest other positive) median"),
    **_rows("rectangles", ABS05, pos_near=f"positives within {NEAR_PX:g} px of another (fraction)"),
    **_rows("rectangles", CENTRE_PX, centre_row="rectangle centre row (px) median",
            centre_col="rectangle centre column (px) median"),
    **_rows("rectangles", ABS05,
            pos_plates_on="positives with their plates on the object (fraction, background object)",
            pos_plates_on_mix="positives with their plates on the object at the reference's object mix "
                              "(fraction, background object)",
            neg_middle_off="negatives with the middle off the object (fraction, background object)"),
    **_rows("depth", REL15, object_px_depth="object size from depth (px, mask on the object) median",
            object_px_background="object size from the background (px) median"),
    **_rows("depth", ABS05, depth_mask_off="depth object mask off the object (fraction of images)"),
    **_rows("depth", REL50, table_rms="table residual rms (mm)"),
    **_rows("depth", REL15, table_gradient="table range gradient at the positives (mm per px) median"),
    **_rows("depth", REL50, pixel_noise="pixel noise on the table (mm)"),
    **_rows("depth", ABS05, linear_fraction="linear-run (inpainted) fraction",
            jump_fraction="depth jump (> 2 cm) fraction", hole_fraction="hole (no depth) fraction"),
    **_rows("colour", ABS05, **{f"table_{c}": f"table colour {c} (backgrounds)" for c in "YUV"}),
    **_rows("colour", REL15,
            chroma_distance="object-table chroma distance (UV, object against the background under it) median",
            edge_fringe="colour fringe at the object's edges (opponent colour off the 5x5 median, strongest "
                        "tenth of Y edges) median"),
}
_WHO = {"pos": "positive", "neg": "negative"}


def feature_id(channel: str, label: int, kind: str) -> str:
    """The id of a per-channel feature row: ``feature_<channel>_<pos|neg>_<mean|std|mean_gap>``
    (``mean_gap``: :func:`compare`'s row for a mean, in units of the reference's std)."""
    return f"feature_{channel}_{'pos' if label == 1 else 'neg'}_{kind}"


def accuracy_id(method: str) -> str:
    """The id of a recognition row: ``accuracy_<method>`` (the method's own name, e.g. ``accuracy_sae+bnsae``)."""
    return f"accuracy_{method}"


def row(id_: str) -> Row:
    """The :class:`Row` of a row id: a :data:`ROWS` entry, a feature row (:func:`feature_id`) or
    a recognition row (:func:`accuracy_id`). An unknown id raises ``KeyError`` naming it."""
    if id_ in ROWS:
        return ROWS[id_]
    m = re.fullmatch(r"feature_(\w+?)_(pos|neg)_(mean|std|mean_gap)", id_)
    if m and m.group(1) in CHANNELS:
        c, who, kind = m.groups()
        text = {"mean": "mean", "std": "std", "mean_gap": "mean gap (std)"}[kind]
        return Row("features", f"feature {c} {_WHO[who]} {text}", REL30 if kind == "std" else FEATURE_MEAN_GAP)
    if id_.startswith("accuracy_") and len(id_) > len("accuracy_"):
        return Row("recognition", f"accuracy {id_[len('accuracy_'):]} (%)", POINTS3)
    raise KeyError(f"unknown calibration row id {id_!r} (the fixed ones: {', '.join(ROWS)}; "
                   f"feature_<channel>_<pos|neg>_<mean|std>; accuracy_<method>)")


def tolerance(id_: str) -> Tolerance:
    """The tolerance of row ``id_`` (:func:`row`)."""
    return row(id_).tolerance


# --------------------------------------------------------------------------- per-rectangle and per-image
def rectangle_statistics(ds: CornellDataset) -> pd.DataFrame:
    """One row per usable rectangle (``ds.rectangles()`` order): image_id, label, centre ``cx``,
    ``cy`` (the mean of the 4 vertices), width, height, aspect (``w / h``), angle (degrees of
    ``p1->p2``, modulo 180)."""
    t = ds.rectangles()
    cx, cy, theta, w, h = rect_params(ds.all_rects())
    return pd.DataFrame({"image_id": t.image_id.to_numpy(), "label": t.label.to_numpy(), "cx": cx, "cy": cy,
                         "width": w, "height": h, "aspect": w / np.maximum(h, 1e-9),
                         "angle_deg": np.degrees(theta) % 180.0})


def nearest_distances(centres, groups) -> np.ndarray:
    """Distance from each point of ``centres`` (N, 2) to the nearest other point with the same
    ``groups`` label (NaN where a point is alone in its group)."""
    c, g = np.asarray(centres, dtype=np.float64).reshape(-1, 2), np.asarray(groups)
    out = np.full(len(c), np.nan)
    for key in np.unique(g):
        idx = np.flatnonzero(g == key)
        if len(idx) < 2:
            continue
        d = np.linalg.norm(c[idx, None] - c[None, idx], axis=-1)
        np.fill_diagonal(d, np.inf)
        out[idx] = d.min(1)
    return out


def positive_spacing(rs: pd.DataFrame) -> pd.DataFrame:
    """One row per positive of ``rs`` (a :func:`rectangle_statistics` table): image_id and
    ``nearest`` (px), the distance from its centre to the nearest other positive's centre of the
    same image (NaN for an image's only positive)."""
    p = rs[rs.label == 1]
    ids = p.image_id.to_numpy()
    return pd.DataFrame({"image_id": ids, "nearest": nearest_distances(p[["cx", "cy"]].to_numpy(), ids)})


def angle_concentration(angle_deg) -> float:
    """Mean resultant length of ``2 theta`` (axial data): 0 = uniform over orientations, 1 = one orientation."""
    a = np.radians(np.asarray(angle_deg, dtype=np.float64)) * 2
    if a.size == 0:
        return float("nan")
    return float(np.hypot(np.cos(a).mean(), np.sin(a).mean()))


def distribution_overlap(a, b, bins: int = 24, lo: float = math.log(0.2), hi: float = math.log(5.0)) -> float:
    """Histogram intersection of ``log(a)`` and ``log(b)`` on common bins (values clipped to [lo, hi])."""
    a, b = np.log(np.asarray(a, dtype=np.float64)), np.log(np.asarray(b, dtype=np.float64))
    if a.size == 0 or b.size == 0:
        return float("nan")
    edges = np.linspace(lo, hi, bins + 1)
    ha = np.histogram(np.clip(a, lo, hi), edges)[0] / a.size
    hb = np.histogram(np.clip(b, lo, hi), edges)[0] / b.size
    return float(np.minimum(ha, hb).sum())


def depth_image_statistics(depth: np.ndarray, rgb: np.ndarray | None = None,
                           background: np.ndarray | None = None, pos=None, neg=None) -> dict:
    """Depth-noise statistics of one range image (metres, 0 = no depth), and with ``rgb`` and its
    ``background`` the object from the background image beside the depth mask, and with the
    image's rectangles ``pos``, ``neg`` where their parts lie on it (:func:`background_object`);
    see the module doc."""
    d = np.asarray(depth, dtype=np.float32)
    H, W = d.shape
    b = BORDER
    rgb = np.zeros((H, W, 3), np.uint8) if rgb is None else rgb
    surface = table_surface(d, border=b)
    mask, _ = object_mask(rgb, None, d, _SEARCH, surface=surface)
    inner = (slice(b, H - b), slice(b, W - b))
    res = (d - surface)[inner]
    table = (np.abs(res) < TABLE_BAND_M) & ~mask[inner] & (d[inner] > 0)
    r = res[table]
    rms = 1.4826 * np.median(np.abs(r - np.median(r))) if r.size else np.nan
    dx = np.diff(d[inner], axis=1)[table[:, 1:] & table[:, :-1]]
    pix = 1.4826 * np.median(np.abs(dx - np.median(dx))) / math.sqrt(2) if dx.size else np.nan
    d2 = np.abs(np.diff(d.astype(np.float64), 2, axis=1))
    return {"object_px": float(mask.sum()), "table_rms_mm": 1000 * float(rms), "pixel_noise_mm": 1000 * float(pix),
            "linear_fraction": float((d2 < LINEAR_TOL_M).mean()),
            "jump_fraction": float((np.abs(np.diff(d, axis=1)) > JUMP_M).mean()),
            "hole_fraction": float((~(d > 0)).mean()), "table_gradient_mm_px": _table_gradient(surface, pos),
            **background_object(rgb, background, mask, pos, neg)}


def _table_gradient(surface: np.ndarray, pos) -> float:
    """The fitted table's range gradient (mm per px, magnitude; central differences of
    :func:`bnsae.detection.table_surface`) at the mean centre of an image's finite positives
    (NaN without one): how fast the table's range changes under the rectangles, which the
    camera's tilt and where the object lies both set."""
    P = _finite(pos) if pos is not None else np.zeros((0, 4, 2))
    if not len(P):
        return np.nan
    H, W = surface.shape
    x, y = np.round(P.reshape(-1, 2).mean(0)).astype(int)
    x, y = int(np.clip(x, 1, W - 2)), int(np.clip(y, 1, H - 2))
    return 500.0 * float(np.hypot(surface[y, x + 1] - surface[y, x - 1], surface[y + 1, x] - surface[y - 1, x]))


def _sample_records(ds: CornellDataset, n: int | None, seed: int, whole_objects: bool = False):
    """A seeded sample of about ``n`` of the images with depth (None or too many: all), in id order.

    ``whole_objects`` (where every image names its object): every image of each sampled object,
    objects drawn in a seeded order until the count is nearest ``n``. The real sample is 16 whole
    objects (3.8 images each), so image-wise folds find the object of 97% of its test images among
    the training images; a sample of single images of the 150-image twin has 2 images per object
    and finds 75-82% (docs/twin.md, "Whole objects"). Networks that learn an object's
    look gain from the first, so a size-matched sample keeps objects whole.
    """
    recs = [r for r in ds.records if r.has_depth]
    if n is None or n >= len(recs):
        return recs
    rng = np.random.default_rng(seed)
    if not (whole_objects and all(r.object_id is not None for r in recs)):
        pick = np.sort(rng.choice(len(recs), size=n, replace=False))
        return [recs[i] for i in pick]
    objects, sizes = np.unique([r.object_id for r in recs], return_counts=True)
    chosen, total = set(), 0
    for i in rng.permutation(len(objects)):
        if total >= n:
            break
        if total + sizes[i] - n > n - total:          # this object overshoots by more than it lacks: skip it
            continue
        chosen.add(objects[i])
        total += sizes[i]
    return [r for r in recs if r.object_id in chosen]


def table_colour(rgb: np.ndarray) -> np.ndarray:
    """Median ``(Y, U, V)`` (Lenz step 5's YUV: Y/255, U/128, V/128) of a background image's
    inner frame (``BORDER`` px off each side)."""
    a = np.asarray(rgb)
    H, W = a.shape[:2]
    inner = rgb_to_yuv(np.ascontiguousarray(a[BORDER:H - BORDER, BORDER:W - BORDER, :3])).reshape(-1, 3)
    return np.median(inner.numpy().astype(np.float64), axis=0)


def background_statistics(ds: CornellDataset) -> pd.DataFrame:
    """One row per distinct background image named by ``ds``'s images: path, Y, U, V
    (:func:`table_colour`)."""
    first = {}
    for r in ds.records:
        if r.background_path is not None:
            first.setdefault(r.background_path, r)
    rows = []
    for p in sorted(first):
        y, u, v = table_colour(ds.load_background(first[p]))
        rows.append({"background": str(p), "Y": y, "U": u, "V": v})
    return pd.DataFrame(rows, columns=["background", "Y", "U", "V"])


def _median_uv(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median Lenz (U, V) of ``rgb``'s pixels under ``mask``."""
    return np.median(rgb_to_yuv(np.asarray(rgb)[mask][:, :3]).numpy()[:, 1:], axis=0)


_COVER_U, _COVER_V = np.meshgrid((np.arange(12) + 0.5) / 12,      # a rectangle's sample grid: 12 along
                                   (np.arange(6) + 0.5) / 6,       # p1->p2 (the opening), 6 along p1->p4
                                   indexing="ij")
PLATES_ON, MIDDLE_OFF = 0.7, 0.1            # plates "on the object": coverage above 0.7; middle "off it": below 0.1
_COVER_KEYS = ("pos_n", "pos_plates_on", "neg_n", "neg_middle_off")


def part_coverage(mask: np.ndarray, rects) -> np.ndarray:
    """(n, 3): the share of each rectangle's three parts along the opening p1->p2 (first plate
    third, middle third, second plate third) that lies inside ``mask``, sampled on a 12 x 6 grid
    (:func:`bnsae.rectangles.rect_points`; 4 x 6 points a part, nearest pixel; points outside the
    image count as off the mask). ``rects``: (n, 4, 2) finite corners in Cornell's order."""
    m = np.asarray(mask, dtype=bool)
    P = rect_points(rects, _COVER_U, _COVER_V)                                  # (n, 12, 6, 2)
    x, y = np.round(P[..., 0]).astype(int), np.round(P[..., 1]).astype(int)
    inside = (x >= 0) & (x < m.shape[1]) & (y >= 0) & (y < m.shape[0])
    cov = inside & m[np.clip(y, 0, m.shape[0] - 1), np.clip(x, 0, m.shape[1] - 1)]
    return cov.reshape(len(P), 3, 4 * 6).mean(-1)


def _finite(rects) -> np.ndarray:
    R = np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2)
    return R[np.isfinite(R).all(axis=(1, 2))]


def _coverage_counts(mask: np.ndarray, pos, neg) -> dict:
    """Per image (``_COVER_KEYS``): positives and negatives (finite ones), positives whose plates
    (the mean of the two plate thirds) lie mostly on the object, negatives whose middle third lies
    off it."""
    pos, neg = _finite(pos), _finite(neg)
    cp, cn = part_coverage(mask, pos), part_coverage(mask, neg)
    return {"pos_n": float(len(pos)), "pos_plates_on": float(((cp[:, 0] + cp[:, 2]) / 2 > PLATES_ON).sum()),
            "neg_n": float(len(neg)), "neg_middle_off": float((cn[:, 1] < MIDDLE_OFF).sum())}


MIX_MIN_POSITIVES = 20     # an object name enters the mix-matched plates-on row with this many positives on both roots


def plates_on_by_object(im: pd.DataFrame) -> dict:
    """``{object name: [positives, positives with their plates on the object]}`` over
    :func:`image_statistics` rows (their ``object_name``, ``pos_n`` and ``pos_plates_on``); images
    without a name (no ``z.txt`` line) or without the background object's counts (NaN) are left out."""
    if not len(im) or "object_name" not in im:
        return {}
    sums = im.dropna(subset=["object_name", "pos_n", "pos_plates_on"]).groupby("object_name", sort=False)[
        ["pos_n", "pos_plates_on"]].sum()
    return {str(name): [float(n), float(on)] for name, (n, on) in sums.iterrows()}


def mix_matched_share(a: dict, b: dict, min_positives: int = MIX_MIN_POSITIVES) -> tuple[float, float, list]:
    """The share of positives with their plates on the object on root ``a`` at root ``b``'s object mix:
    ``(sum_o w_o a_o, sum_o w_o b_o, objects)`` over the object names with at least ``min_positives``
    positives on both roots, ``a_o`` and ``b_o`` each root's share among the positives on objects of
    that name and ``w_o`` ``b``'s positives on ``o`` over its positives on them all (a direct
    standardisation; the second number is ``b``'s own share over those objects). ``a``, ``b``:
    :func:`plates_on_by_object`. ``(nan, nan, [])`` when no name qualifies."""
    names = [o for o in b if o in a and min(a[o][0], b[o][0]) >= min_positives]
    if not names:
        return math.nan, math.nan, []
    w = np.array([b[o][0] for o in names], dtype=np.float64)
    w /= w.sum()
    ra = np.array([a[o][1] / a[o][0] for o in names])
    rb = np.array([b[o][1] / b[o][0] for o in names])
    return float(w @ ra), float(w @ rb), names


FRINGE_GROW, FRINGE_TOP, FRINGE_MIN = 7, 0.10, 50    # px around the object; the strongest tenth of its Y edges


def edge_fringe(rgb: np.ndarray, mask: np.ndarray) -> float:
    """The colour fringe at the object's edges: over the pixels within ``FRINGE_GROW`` px of the
    object ``mask`` whose luminance gradient (Sobel of Lenz's Y) is among the strongest
    ``FRINGE_TOP`` of them there, the mean distance between a pixel's colour and the 5 x 5 median of
    its neighbourhood's, in the opponent axes ``(R - G, B - (R + G) / 2) / 255`` (zero for every grey,
    which Lenz's U and V are not: his U of grey g is -0.0559 g / 128). A demosaiced colour camera (the
    Kinect's is a Bayer sensor) puts false colour on luminance edges: 0 for a grey object on a grey
    table, and for any image tinted uniformly. NaN with fewer than
    ``FRINGE_MIN`` edge pixels."""
    mask = np.asarray(mask, bool)
    rgb = np.asarray(rgb)[..., :3].astype(np.float32)
    y = np.ascontiguousarray(rgb_to_yuv(rgb).numpy()[..., 0])
    grad = np.hypot(cv2.Sobel(y, cv2.CV_32F, 1, 0), cv2.Sobel(y, cv2.CV_32F, 0, 1))
    near = cv2.dilate(mask.astype(np.uint8), np.ones((2 * FRINGE_GROW + 1,) * 2, np.uint8)) > 0
    if near.sum() < FRINGE_MIN:
        return float("nan")
    edge = near & (grad >= np.quantile(grad[near], 1.0 - FRINGE_TOP)) & (grad > 0)
    if edge.sum() < FRINGE_MIN:
        return float("nan")
    opp = ((rgb[..., 0] - rgb[..., 1]) / 255.0, (rgb[..., 2] - 0.5 * (rgb[..., 0] + rgb[..., 1])) / 255.0)
    dev = [o - cv2.medianBlur(np.ascontiguousarray(o, dtype=np.float32), 5) for o in opp]
    return float(np.hypot(*dev)[edge].mean())


def background_object(rgb: np.ndarray, background: np.ndarray | None, depth_mask: np.ndarray,
                      pos=None, neg=None) -> dict:
    """The object as detection finds it (Lenz's step 1 with a background image,
    ``sum_c |RGB - background| > 100``, :func:`bnsae.detection.object_mask`) beside the depth mask:
    ``object_bg_px`` (its size) and ``depth_mask_off`` (1.0 when under 20% of the depth mask lies on
    it: the depth blob is not the object), and ``chroma_contrast``: the distance in Lenz's (U, V)
    between the object's median colour and the median colour of the background image under the
    same pixels (the table the object hides; NaN without object pixels), and ``edge_fringe``
    (:func:`edge_fringe` about that object). With the image's
    rectangles ``pos`` and ``neg`` also the counts of :func:`_coverage_counts` (where their parts
    lie on that object, :func:`part_coverage`). All NaN without a background."""
    cover = pos is not None and neg is not None
    if background is None:
        return dict.fromkeys(("object_bg_px", "depth_mask_off", "chroma_contrast", "edge_fringe")
                             + (_COVER_KEYS if cover else ()),
                             np.nan)
    mask, _ = object_mask(rgb, background, None, _SEARCH)
    on = (mask & depth_mask).sum() / max(int(depth_mask.sum()), 1)
    chroma = float(np.hypot(*(_median_uv(rgb, mask) - _median_uv(background, mask)))) if mask.any() else np.nan
    return {"object_bg_px": float(mask.sum()), "depth_mask_off": float(on < DEPTH_MASK_ON),
            "chroma_contrast": chroma, "edge_fringe": edge_fringe(rgb, mask),
            **(_coverage_counts(mask, pos, neg) if cover else {})}


def image_statistics(ds: CornellDataset, images: int | None = None, seed: int = 0) -> pd.DataFrame:
    """One row per image of a seeded sample of ``images`` (None: all): counts, depth statistics and
    the object from the background image (:func:`background_object`)."""
    rows, backgrounds = [], {}                   # each background file read once (11 serve 885 twin images)
    for rec in _sample_records(ds, images, seed):
        depth = ds.load_depth(rec)
        if depth is None:
            continue
        if rec.background_path not in backgrounds:
            backgrounds[rec.background_path] = ds.load_background(rec)
        rows.append({"image_id": rec.image_id, "object_name": rec.object_name,
                     "positives": len(rec.pos), "negatives": len(rec.neg),
                     **depth_image_statistics(depth, ds.load_rgb(rec), backgrounds[rec.background_path],
                                              rec.pos, rec.neg)})
    return pd.DataFrame(rows)


def depth_object_size(im: pd.DataFrame) -> float:
    """Median depth-mask object size (``object_px``) of :func:`image_statistics` rows, leaving out the
    images whose depth mask lies off the object (``depth_mask_off`` 1; NaN, no background: kept). On
    those the mask is another blob: on the real sample, 7 of 61 images (flat sunglasses and markers)
    give blobs of about 7400 px, which lift the median of all 61 from 2322 px to 2655 px."""
    return float(im.object_px[~(im.depth_mask_off == 1)].median())


def feature_statistics(x, mask, y, threshold: float = 0.75) -> pd.DataFrame:
    """Per (channel, class): mean and std of feature entries inside the binarised mask."""
    x, m, y = np.asarray(x), np.asarray(mask) > threshold, np.asarray(y)
    S = x.shape[1] // len(CHANNELS)
    rows = []
    for c, name in enumerate(CHANNELS):
        sl = slice(c * S, (c + 1) * S)
        for lab in (1, 0):
            v = x[y == lab, sl][m[y == lab, sl]].astype(np.float64)
            rows.append({"channel": name, "label": lab, "mean": v.mean() if v.size else np.nan,
                         "std": v.std() if v.size else np.nan, "n": int(v.size)})
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------- recognition
def study_of(root, prof: config.Profile, images: int | None = None, seed: int = 0,
             progress: bool = False) -> Study:
    """A :class:`~bnsae.experiments.recognition.Study` of ``root`` (a Cornell root, or a loaded
    :class:`CornellDataset` such as a subset of one; or a seeded sample of about ``images`` of its
    images, whole objects where the images name them, as the real sample is), features from
    ``prof.features``."""
    ds = root if isinstance(root, CornellDataset) else load_dataset(root)
    if images is not None and images < len(ds):
        ds = ds.subset([r.image_id for r in _sample_records(ds, images, seed, whole_objects=True)])
    fs = dataset_features(ds, prof.features, progress=progress)
    table = ds.rectangles()
    key = pd.MultiIndex.from_arrays([np.asarray(fs.image_ids), np.asarray(fs.rect_index)])
    table = table.set_index(["image_id", "rect_index"]).loc[key].reset_index()
    fp = data_fingerprint(fs.x, fs.mask, fs.y, fs.rects, fs.image_ids, fs.rect_index)
    return Study(Path(ds.root), ds, fs, table, prof, fingerprint=fp)


def logistic_regression_cv(study: Study, k: int = 5, seed: int = 0, C: float = 0.01) -> pd.DataFrame:
    """Logistic regression on the 4032 whitened features (training-fold whitening), image-wise k folds.

    One row per fold: fold, accuracy, n_test. The folds are
    :func:`bnsae.data.splits.kfold_indices` over image ids with ``seed``, the same
    as :func:`~bnsae.experiments.recognition.cross_validation`'s.
    """
    fs = study.features
    rows = []
    for f, (tr, te) in enumerate(kfold_indices(group_column(study.table, "image"), k, seed)):
        xtr, _, xte, _, _ = prepare_inputs(fs.subset(tr), fs.subset(te), study.prof.features)
        clf = LogisticRegression(C=C, max_iter=2000).fit(np.asarray(xtr), study.y[tr])
        rows.append({"fold": f, "accuracy": float(clf.score(np.asarray(xte), study.y[te])), "n_test": len(te)})
    return pd.DataFrame(rows)


def recognition_statistics(study: Study, networks=(), k: int = 5, seed: int = 0, C: float = 0.01,
                           progress: bool = False, baselines=()) -> pd.DataFrame:
    """Image-wise k-fold accuracy (%) of chance, shape, logistic regression, the hand-crafted
    ``baselines`` (e.g. ``"jiang"``) and ``networks``: one row per method with mean and std over
    folds, in that order."""
    methods = ["chance", "shape", *baselines, *networks]
    cv = cross_validation(study, methods, k, "image", seed, progress).set_index("method")
    rows = [{"method": m, "accuracy_%": 100 * float(cv.loc[m, "accuracy_mean"]),
             "std_%": 100 * float(cv.loc[m, "accuracy_std"])} for m in methods]
    lr = logistic_regression_cv(study, k, seed, C)
    rows.insert(2, {"method": "logreg", "accuracy_%": 100 * lr.accuracy.mean(), "std_%": 100 * lr.accuracy.std(ddof=0)})
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------- all statistics of a root
def statistics(root, prof: config.Profile | None = None, recognition: bool = True, networks=None,
               images: int | None = None, progress: bool = False) -> pd.DataFrame:
    """Every calibration statistic of ``root``: rows ``group, id, statistic, value`` (:func:`row`).

    ``images``: a seeded sample of the root's images for every statistic (None: all);
    the depth statistics use at most ``config.calibration(prof).depth_images`` of them.
    ``networks``: the network variants of the recognition rows (default: the profile's).
    The recognition rows are the mean over ``CalibrationConfig.fold_seeds`` fold assignments
    (``spread``: the mean std over folds; ``sample_spread``: the std over assignments).
    """
    prof = prof or config.profile()
    cal = config.calibration(prof)
    networks = cal.networks if networks is None else tuple(networks)
    study = study_of(root, prof, images, cal.seed, progress)
    ds = study.ds
    rows = []

    def add(id_, value, **extra):
        r = row(id_)
        rows.append({"group": r.group, "id": id_, "statistic": r.statistic, "value": float(value), **extra})

    rs = rectangle_statistics(ds)
    n_img = len(ds)
    add("pos_per_image", rs.label.sum() / n_img)
    add("neg_per_image", (rs.label == 0).sum() / n_img)
    for lab, who in ((1, "pos"), (0, "neg")):
        g = rs[rs.label == lab]
        add(f"{who}_width", g.width.median())
        add(f"{who}_height", g.height.median())
        add(f"{who}_aspect", g.aspect.median())
        add(f"{who}_angle_conc", angle_concentration(g.angle_deg))
    add("aspect_overlap", distribution_overlap(rs.aspect[rs.label == 1], rs.aspect[rs.label == 0]))
    sp = positive_spacing(rs).nearest.dropna()
    add("pos_spacing", sp.median())
    add("pos_near", (sp < NEAR_PX).mean())
    add("centre_row", rs.cy.median())
    add("centre_col", rs.cx.median())
    im = image_statistics(ds, cal.depth_images, cal.seed)
    add("pos_plates_on", im.pos_plates_on.sum() / im.pos_n.sum() if im.pos_n.sum() > 0 else np.nan)
    add("neg_middle_off", im.neg_middle_off.sum() / im.neg_n.sum() if im.neg_n.sum() > 0 else np.nan)
    add("object_px_depth", depth_object_size(im))
    add("object_px_background", im.object_bg_px.median())
    add("depth_mask_off", im.depth_mask_off.mean())
    add("table_rms", im.table_rms_mm.median())
    add("table_gradient", im.table_gradient_mm_px.median())
    add("pixel_noise", im.pixel_noise_mm.median())
    add("linear_fraction", im.linear_fraction.mean())
    add("jump_fraction", im.jump_fraction.mean())
    add("hole_fraction", im.hole_fraction.mean())
    bg = background_statistics(ds)
    for c in "YUV":
        add(f"table_{c}", bg[c].median() if len(bg) else np.nan)
    add("chroma_distance", im.chroma_contrast.median())
    add("edge_fringe", im.edge_fringe.median())
    fst = feature_statistics(study.features.x, study.features.mask, study.y, prof.features.mask_threshold)
    for r in fst.itertuples():
        add(feature_id(r.channel, r.label, "mean"), r.mean, scale=float(r.std))
        add(feature_id(r.channel, r.label, "std"), r.std)
    out = pd.DataFrame(rows)
    if recognition:
        seeds = range(cal.seed, cal.seed + cal.fold_seeds)
        out = pd.concat([out, _averaged_recognition([(study, s) for s in seeds], networks, cal, progress)],
                        ignore_index=True)
    out.attrs.update(root=str(study.root), images=n_img, rectangles=len(rs), plates_on_by_object=plates_on_by_object(im),
                     protocol=f"image-wise {cal.folds}-fold, mean over fold seeds {cal.seed}-{cal.seed + cal.fold_seeds - 1}")
    return out


def compare(a: pd.DataFrame, b: pd.DataFrame, names=("twin", "real")) -> pd.DataFrame:
    """Two :func:`statistics` tables side by side, matched on ``id``: ``group, id, statistic, <a>,
    <b>, gap, tolerance, pass, judged``.

    ``gap = a - b`` (for a feature mean: ``(a - b) / std_b``, the row's id ``..._mean_gap``); a
    statistic missing on one side has a NaN there and fails. Recognition rows also give each
    side's spread over folds. ``judged`` is True on every row but one: where both tables carry
    per-object plates-on counts and the share at ``b``'s object mix (:func:`mix_matched_share`,
    row ``pos_plates_on_mix``) is finite on both sides, the plain ``pos_plates_on`` row is shown
    with its ``pass`` but not judged; the matched row after it is. The plain share also measures
    which objects the images happen to show (on the real sample boxes and shoes hold 44% of the
    positives, against 4% of Cornell's images by ``z.txt``).
    """
    na, nb = names
    A = a.set_index("id")
    B = b.set_index("id")
    order = list(dict.fromkeys(list(b["id"]) + list(a["id"])))
    rows = []
    for s in order:
        va = float(A.value.get(s, np.nan))
        vb = float(B.value.get(s, np.nan))
        id_, gap = s, va - vb
        if row(s).group == "features" and s.endswith("_mean"):
            scale = float(B["scale"].get(s, np.nan)) if "scale" in B else np.nan
            id_ = s + "_gap"
            gap = (va - vb) / scale if scale and np.isfinite(scale) else np.nan
            ok = tolerance(id_).passes(gap, 0.0)
        else:
            ok = tolerance(id_).passes(va, vb)
        r = row(id_)
        out_row = {"group": r.group, "id": id_, "statistic": r.statistic, na: va, nb: vb, "gap": gap,
                   "tolerance": str(r.tolerance), "pass": ok}
        if r.group == "recognition":
            out_row[f"{na} spread"] = float(A["spread"].get(s, np.nan)) if "spread" in A else np.nan
            out_row[f"{nb} spread"] = float(B["spread"].get(s, np.nan)) if "spread" in B else np.nan
            for who, T in ((na, A), (nb, B)):
                if "sample_spread" in T:
                    out_row[f"{who} sample spread"] = float(T["sample_spread"].get(s, np.nan))
        rows.append(out_row)
    fa, fb = a.attrs.get("plates_on_by_object"), b.attrs.get("plates_on_by_object")
    if fa is not None and fb is not None:            # after the plain row: the same at b's object mix
        va, vb, _ = mix_matched_share(fa, fb)
        r = row("pos_plates_on_mix")
        plain = next((i for i, x in enumerate(rows) if x["id"] == "pos_plates_on"), None)
        rows.insert(len(rows) if plain is None else plain + 1,
                    {"group": r.group, "id": "pos_plates_on_mix", "statistic": r.statistic, na: va, nb: vb,
                     "gap": va - vb, "tolerance": str(r.tolerance), "pass": r.tolerance.passes(va, vb)})
        if plain is not None and np.isfinite(va) and np.isfinite(vb):
            rows[plain]["judged"] = False           # shown beside it; the matched row is the one judged
    for x in rows:
        x.setdefault("judged", True)
    out = pd.DataFrame(rows)
    out.attrs.update({na: a.attrs, nb: b.attrs})
    return out


def size_matched_recognition(root, prof: config.Profile, images: int, networks=None, samples: int | None = None,
                             progress: bool = False) -> pd.DataFrame:
    """Recognition rows of ``root`` measured on ``samples`` seeded samples of ``images`` of its
    images (seeds ``cal.seed``, ``cal.seed + 1``, ...; each with its own image-wise folds),
    averaged: rows ``group, id, statistic, value, spread`` (spread: the mean over samples of the
    std over folds) plus ``sample_spread`` (the std of the samples' means, ddof 0)."""
    cal = config.calibration(prof)
    networks = cal.networks if networks is None else tuple(networks)
    samples = cal.size_samples if samples is None else int(samples)
    seeds = range(cal.seed, cal.seed + samples)
    return _averaged_recognition(((study_of(root, prof, images, s, progress), s) for s in seeds),
                                 networks, cal, progress)


def _averaged_recognition(runs, networks, cal: config.CalibrationConfig, progress: bool) -> pd.DataFrame:
    """:func:`recognition_statistics` of each ``(study, fold seed)`` in ``runs`` (samples of a
    root, or one root under several fold assignments), averaged: rows ``group, id, statistic,
    value, spread`` (the mean over runs of the std over folds) and ``sample_spread`` (the std of the
    runs' means, ddof 0). The networks' folds of all runs are trained first, as many at once as
    there are CPUs (:func:`~bnsae.experiments.recognition.fill_cross_validation`)."""
    runs = list(runs)
    # method by method: runs trained at once then have different data (sae-reg and sae+bnsae share
    # a run's layer 1, which one of them trains while the other waits for its cache entry)
    fill_cross_validation([(st, m, cal.folds, "image", s) for m in networks for st, s in runs], progress=progress)
    rec = pd.concat([recognition_statistics(st, networks, cal.folds, s, cal.logreg_C, progress, cal.baselines)
                     for st, s in runs],
                    ignore_index=True)
    agg = rec.groupby("method", sort=False).agg(value=("accuracy_%", "mean"), spread=("std_%", "mean"),
                                                sample_spread=("accuracy_%", lambda v: float(np.std(v))))
    return pd.DataFrame([{"group": "recognition", "id": accuracy_id(m), "statistic": row(accuracy_id(m)).statistic,
                          "value": float(r.value), "spread": float(r.spread),
                          "sample_spread": float(r.sample_spread)}
                         for m, r in agg.iterrows()])


def _save_table(t: pd.DataFrame, tmp) -> None:
    Path(tmp).write_text(json.dumps({"table": t.to_dict(orient="split"), "attrs": t.attrs}, default=str))


def _load_table(path) -> pd.DataFrame:
    d = json.loads(Path(path).read_text())
    t = pd.DataFrame(d["table"]["data"], columns=d["table"]["columns"])
    t.attrs.update(d["attrs"])
    return t


def _cached_table(build, **parts) -> pd.DataFrame:
    """A statistics table through the cache (kind ``calibration``), keyed by ``parts``; the values
    round-trip exactly (floats as JSON's shortest repr)."""
    key = cache.make_key(("features", "train", "calibration"), **parts)
    return cache.cached("calibration", key, "json", build, _save_table, _load_table)


def reference_statistics(root, prof: config.Profile | None = None, recognition: bool = True, networks=None,
                         progress: bool = False) -> pd.DataFrame:
    """:func:`statistics` of a reference root (the real sample) on all its images, cached (kind
    ``calibration``) by the root's :func:`~bnsae.data.cornell.content_sha256`, the profile's recognition settings
    (:func:`bnsae.config.recognition_key`), its :class:`~bnsae.config.CalibrationConfig` and the
    networks: its recognition rows train every network on every fold of every fold seed (75
    trainings in the paper profile), and they are the same for every twin compared with it.
    ``attrs["root"]`` is ``root``."""
    prof = prof or config.profile()
    cal = config.calibration(prof)
    networks = cal.networks if networks is None else tuple(networks)
    t = _cached_table(lambda: statistics(root, prof, recognition, networks, None, progress),
                      content=content_sha256(root), profile=config.recognition_key(prof),
                      calibration=dataclasses.asdict(cal), networks=list(networks), recognition=bool(recognition))
    t.attrs["root"] = str(Path(root))
    return t


def twin_statistics(twin_root, n_reference: int, prof: config.Profile | None = None, recognition: bool = True,
                    networks=None, images: int | None = None, progress: bool = False) -> pd.DataFrame:
    """The twin's side of :func:`calibration_table`, cached (kind ``calibration``) by the root and
    its :func:`~bnsae.data.cornell.root_fingerprint` (names, sizes, times of its files, as its
    features are) and the settings, so that a second run reads it: the depth statistics of every
    image and the size-matched samples' recognition rows take minutes.

    With ``CalibrationConfig.match_size`` (and ``images`` None) the recognition rows come from
    :func:`size_matched_recognition` on samples of ``n_reference`` images (the reference's count),
    the other rows from all the twin's images; ``images`` samples the twin for every row instead."""
    prof = prof or config.profile()
    cal = config.calibration(prof)
    networks = cal.networks if networks is None else tuple(networks)
    matched = recognition and cal.match_size and images is None and len(load_dataset(twin_root)) > n_reference

    def build():
        if not matched:
            return statistics(twin_root, prof, recognition, networks, images, progress)
        a = statistics(twin_root, prof, False, networks, None, progress)
        rec = size_matched_recognition(twin_root, prof, n_reference, networks, None, progress)
        attrs = dict(a.attrs, recognition=f"{cal.size_samples} seeded samples of {n_reference} images, averaged")
        a = pd.concat([a, rec], ignore_index=True)
        a.attrs.update(attrs)
        return a

    root = Path(twin_root).resolve()
    return _cached_table(build, root=str(root), fingerprint=root_fingerprint(root), profile=config.recognition_key(prof),
                         calibration=dataclasses.asdict(cal), networks=list(networks), recognition=bool(recognition),
                         images=images, reference_images=int(n_reference) if matched else None)


def calibration_table(twin_root, real_root, prof: config.Profile | None = None, recognition: bool = True,
                      networks=None, images: int | None = None, progress: bool = False) -> pd.DataFrame:
    """:func:`compare` of the twin at ``twin_root`` (:func:`twin_statistics`) against the real
    sample at ``real_root`` (:func:`reference_statistics`)."""
    prof = prof or config.profile()
    b = reference_statistics(real_root, prof, recognition, networks, progress)
    a = twin_statistics(twin_root, int(b.attrs["images"]), prof, recognition, networks, images, progress)
    return compare(a, b, ("twin", "real"))


def print_table(twin_root, real_root, recognition: bool = False, profile=None, networks=None,
                file=None) -> pd.DataFrame:
    """Print :func:`calibration_table` of ``twin_root`` against ``real_root`` (one line per row: id,
    twin, real, gap, tolerance, pass; ``*`` marks a judged row outside tolerance, ``-`` the row shown
    and not judged) and the count of judged rows within tolerance; returns the table.

    ``recognition`` False (the default) leaves out the recognition rows, which train networks on
    many folds and samples (minutes); ``profile``: a profile or its name (default the active one);
    ``networks``: the network rows (default the profile's)."""
    prof = config.profile(profile)
    t = calibration_table(twin_root, real_root, prof, recognition=recognition, networks=networks)
    out = file or sys.stdout
    w = max(len(i) for i in t["id"])
    print(f"calibration ({prof.name} profile): twin {twin_root} against real {real_root}", file=out)
    print(f"{'id':<{w}}  {'twin':>10}  {'real':>10}  {'gap':>10}  {'tolerance':>9}  pass", file=out)
    for d in t.to_dict("records"):
        mark = "-" if not d["judged"] else " " if d["pass"] else "*"
        print(f"{d['id']:<{w}}  {d['twin']:>10.4g}  {d['real']:>10.4g}  {d['gap']:>+10.3g}  {d['tolerance']:>9}  "
              f"{'yes' if d['pass'] else 'no'} {mark}", file=out)
    judged = t[t["judged"]]
    print(f"{int(judged['pass'].sum())} of {len(judged)} judged rows within tolerance", file=out)
    return t
