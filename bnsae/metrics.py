"""Grasp-rectangle metrics: exact polygon IoU, angle difference, the rectangle metric.

The *rectangle metric* (Jiang et al. 2011, used by Lenz et al. and by Shao et
al., METHOD.md s.8): a predicted rectangle is correct when, for at least one
positive ground-truth rectangle, (i) the grasp angles differ by at most 30
degrees (angles compared modulo 180 degrees) and (ii) their Jaccard index
(intersection over union) exceeds 25%. Shao et al.'s Tables II and IV report,
per object, the IoU of the top-1 detected rectangle with the best-matching
positive rectangle; :func:`rectangle_metric` returns that as ``best_iou``.

Rectangles follow ``docs/architecture.md``: ``(K, 4, 2)`` arrays of ``(x, y)``
vertices ``p1..p4``; the angle is ``atan2(y2 - y1, x2 - x1)`` (edge p1->p2,
the closing direction). Both vertex handednesses occur in the real files;
everything here works for either.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

_EPS = 1e-9
ANGLE_TOL_DEG = 30.0     # the rectangle metric: angle within 30 degrees ...
IOU_THRESH = 0.25        # ... and Jaccard index above 25% (Jiang et al. 2011)


# --------------------------------------------------------------------------- polygon helpers
def polygon_area(poly: np.ndarray) -> np.ndarray:
    """Unsigned shoelace area of polygons ``(..., V, 2)`` -> ``(...)``."""
    return np.abs(_signed_area(np.asarray(poly, dtype=np.float64)))


def _signed_area(p: np.ndarray) -> np.ndarray:
    x, y = p[..., 0], p[..., 1]
    return 0.5 * (x * np.roll(y, -1, -1) - np.roll(x, -1, -1) * y).sum(-1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[...,0]


def _inside(points: np.ndarray, poly: np.ndarray, orient: np.ndarray) -> np.ndarray:
    """Whether ``points (..., P, 2)`` lie in (or on) the convex ``poly (..., 4, 2)``.

    ``orient (...)`` is the sign of the polygon's signed area, so clockwise and
    counter-clockwise vertex orders both work.
    """
    edge = np.roll(poly, -1, -2) - poly                                # (..., 4, 2)
    rel = points[..., :, None, :] - poly[..., None, :, :]              # (..., P, 4, 2)
    side = _cross(edge[..., None, :, :], rel) * orient[..., None, None]
    scale = np.abs(edge).sum(-1).max(-1)[..., None, None] + 1.0        # tolerance ~ size
    return (side >= -_EPS * scale * scale).all(-1)                     # (..., P)


def _pair_intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact intersection area of convex quadrilaterals paired along the leading axis.

    ``a, b`` are ``(P, 4, 2)``. The intersection of two convex polygons is the
    convex polygon whose vertices are the vertices of each inside the other
    and the crossing points of their edges (at most 4 + 4 + 16 candidates).
    The candidates are ordered by angle around their mean and the shoelace
    formula gives the area; absent candidates repeat the last present one,
    which adds zero-area terms.
    """
    P = a.shape[0]
    oa = np.sign(_signed_area(a))
    ob = np.sign(_signed_area(b))
    a_in_b = _inside(a, b, ob)                                         # (P, 4)
    b_in_a = _inside(b, a, oa)                                         # (P, 4)

    # edge i of a: a_i + t r_i ; edge j of b: b_j + u s_j ; all 16 pairs
    r = (np.roll(a, -1, 1) - a)[:, :, None, :]                         # (P, 4, 1, 2)
    s = (np.roll(b, -1, 1) - b)[:, None, :, :]                         # (P, 1, 4, 2)
    qp = b[:, None, :, :] - a[:, :, None, :]                           # (P, 4, 4, 2)
    denom = _cross(r, s)                                               # (P, 4, 4)
    par = np.abs(denom) < _EPS * (np.abs(r).sum(-1) * np.abs(s).sum(-1) + _EPS)
    safe = np.where(par, 1.0, denom)
    t = _cross(qp, s) / safe
    u = _cross(qp, r) / safe
    hit = ~par & (t >= -1e-12) & (t <= 1 + 1e-12) & (u >= -1e-12) & (u <= 1 + 1e-12)
    xpts = a[:, :, None, :] + t[..., None] * r                         # (P, 4, 4, 2)

    pts = np.concatenate([a, b, xpts.reshape(P, 16, 2)], axis=1)       # (P, 24, 2)
    ok = np.concatenate([a_in_b, b_in_a, hit.reshape(P, 16)], axis=1)  # (P, 24)
    n = ok.sum(1)
    centre = (pts * ok[..., None]).sum(1) / np.maximum(n, 1)[:, None]  # (P, 2)
    ang = np.arctan2(pts[..., 1] - centre[:, None, 1], pts[..., 0] - centre[:, None, 0])
    ang = np.where(ok, ang, np.inf)
    order = np.argsort(ang, axis=1, kind="stable")
    # present points first (sorted by angle); absent slots repeat the last present one
    idx = np.minimum(np.arange(24)[None, :], np.maximum(n - 1, 0)[:, None])
    order = np.take_along_axis(order, idx, axis=1)
    poly = np.take_along_axis(pts, order[..., None], axis=1)           # (P, 24, 2)
    area = np.abs(_signed_area(poly))
    return np.where(n >= 3, area, 0.0)


# --------------------------------------------------------------------------- IoU
def rect_iou(a, b, chunk: int = 200_000) -> np.ndarray:
    """Exact Jaccard index of every pair of convex quadrilaterals: ``(N,4,2), (M,4,2) -> (N,M)``.

    The "IoU > 25%" half of the rectangle metric (METHOD.md s.8). Vectorised
    over all pairs (convex-polygon intersection, no rasterisation), computed in
    float64 in chunks of ``chunk`` pairs. A single rectangle ``(4, 2)`` is
    accepted on either side.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4, 2)
    N, M = len(a), len(b)
    out = np.zeros((N, M))
    if N == 0 or M == 0:
        return out
    area_a = polygon_area(a)
    area_b = polygon_area(b)
    ii, jj = np.divmod(np.arange(N * M), M)
    flat = out.reshape(-1)
    for s in range(0, N * M, chunk):
        i, j = ii[s:s + chunk], jj[s:s + chunk]
        inter = _pair_intersection_area(a[i], b[j])
        union = area_a[i] + area_b[j] - inter
        flat[s:s + chunk] = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    return np.clip(out, 0.0, 1.0)


# --------------------------------------------------------------------------- angles
def rect_angle(rects) -> np.ndarray:
    """Grasp angle ``atan2(y2 - y1, x2 - x1)`` of rectangles ``(K,4,2)`` -> ``(K,)`` radians."""
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2)
    e = r[:, 1] - r[:, 0]
    return np.arctan2(e[:, 1], e[:, 0])


def angle_difference(theta_a, theta_b) -> np.ndarray:
    """Difference of grasp angles modulo pi, in ``[0, pi/2]`` (broadcasting).

    A grasp rectangle is symmetric under a half turn, so 10 and 190 degrees
    are the same grasp and 170 vs 10 degrees differ by 20 degrees.
    """
    d = np.mod(np.asarray(theta_a, dtype=np.float64) - np.asarray(theta_b, dtype=np.float64), np.pi)
    return np.minimum(d, np.pi - d)


# --------------------------------------------------------------------------- rectangle metric
class RectangleMatch(NamedTuple):
    """Result of :func:`rectangle_metric` (unpacks as ``correct, best_iou``)."""
    correct: np.ndarray | bool      # the rectangle metric (angle <= tol and IoU > thresh)
    best_iou: np.ndarray | float    # max IoU over all positives (Tables II / IV)


def _passes(iou, dang, angle_tol_deg: float, iou_thresh: float):
    """The rectangle metric's test on IoUs and angle differences (radians) of pairs."""
    return (dang <= np.deg2rad(angle_tol_deg) + 1e-9) & (iou > iou_thresh)


def paired_rectangle_metric(pred, ref, ref_index, angle_tol_deg: float = ANGLE_TOL_DEG,
                            iou_thresh: float = IOU_THRESH) -> np.ndarray:
    """The rectangle metric of each ``pred[i]`` (``(N, 4, 2)``) against its own reference
    ``ref[ref_index[i]]`` only (``ref`` ``(K, 4, 2)``) -> ``(N,)`` bool, e.g. whether a
    perturbed positive still passes against the positive it came from."""
    p = np.asarray(pred, dtype=np.float64).reshape(-1, 4, 2)
    r = np.asarray(ref, dtype=np.float64).reshape(-1, 4, 2)
    k = np.asarray(ref_index, dtype=np.int64).reshape(-1)
    if len(k) != len(p):
        raise ValueError(f"{len(p)} rectangles but {len(k)} reference indices")
    if len(p) == 0:
        return np.zeros(0, bool)
    iou = rect_iou(p, r)[np.arange(len(p)), k]                              # (N, K) -> each one's own
    return _passes(iou, angle_difference(rect_angle(p), rect_angle(r)[k]), angle_tol_deg, iou_thresh)


def rectangle_metric(pred, gt_pos, angle_tol_deg: float = ANGLE_TOL_DEG, iou_thresh: float = IOU_THRESH) -> RectangleMatch:
    """The rectangle metric of METHOD.md s.8 for one or many predicted rectangles.

    ``pred`` is ``(4, 2)`` (returns Python ``bool``/``float``) or ``(N, 4, 2)``
    (returns ``(N,)`` arrays). ``correct``: some positive rectangle of
    ``gt_pos (K, 4, 2)`` has angle difference ``<= angle_tol_deg`` **and**
    IoU ``> iou_thresh`` with the prediction. ``best_iou``: the largest IoU
    with any positive regardless of angle, what Shao et al.'s Tables II and IV
    report. With no positives: ``correct = False``, ``best_iou = nan``.
    """
    single = np.asarray(pred).ndim == 2
    p = np.asarray(pred, dtype=np.float64).reshape(-1, 4, 2)
    g = np.asarray(gt_pos, dtype=np.float64).reshape(-1, 4, 2)
    if len(g) == 0:
        correct, best = np.zeros(len(p), bool), np.full(len(p), np.nan)
    else:
        iou = rect_iou(p, g)                                                   # (N, K)
        dang = angle_difference(rect_angle(p)[:, None], rect_angle(g)[None, :])  # (N, K)
        ok = _passes(iou, dang, angle_tol_deg, iou_thresh)
        correct, best = ok.any(1), iou.max(1)
    if single:
        return RectangleMatch(bool(correct[0]), float(best[0]))
    return RectangleMatch(correct, best)
