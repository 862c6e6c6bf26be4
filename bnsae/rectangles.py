"""Grasp-rectangle geometry, the one home for it: parameters <-> vertices, area, angle,
crop frames and the exact Jaccard index (IoU).

Conventions (``docs/architecture.md``; docs/method.md s.2): a rectangle is a ``(4, 2)``
array of ``(x, y)`` image vertices ``p1..p4`` in file order, many of them ``(K, 4, 2)``.
The grasp angle is ``theta = atan2(y2 - y1, x2 - x1)``, the direction of the edge
``p1->p2`` (the gripper's closing direction); ``width = |p1 p2|`` is the opening and
``height = |p2 p3|`` the plate length. The real files mix both vertex windings;
everything here works for either.

This module sits at the bottom of the package (numpy only; :func:`rect_frames` works on
the torch tensors it is given), so that the data readers, the features, the metric and
the search all share it.
"""
from __future__ import annotations

import numpy as np

_EPS = 1e-9


# --------------------------------------------------------------------------- params <-> vertices
def rect_angle(rects) -> np.ndarray:
    """Grasp angle ``atan2(y2 - y1, x2 - x1)`` of rectangles ``(K, 4, 2)`` -> ``(K,)`` radians."""
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2)
    e = r[:, 1] - r[:, 0]
    return np.arctan2(e[:, 1], e[:, 0])


def rect_params(rects):
    """Centre, angle and side lengths of rectangles ``(K, 4, 2)`` (Jiang et al.'s five numbers).

    Returns ``(cx, cy, theta, width, height)``: ``theta`` is :func:`rect_angle` (the
    direction of p1->p2, the gripper's closing direction, measured on the real sample),
    ``width = |p1 p2|`` the opening and ``height = |p2 p3|`` the plate length.
    """
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2)
    c = r.mean(axis=1)
    e12 = r[:, 1] - r[:, 0]
    e23 = r[:, 2] - r[:, 1]
    return c[:, 0], c[:, 1], rect_angle(r), np.hypot(*e12.T), np.hypot(*e23.T)


def rects_from_params(cx, cy, theta, width, height, flip=False) -> np.ndarray:
    """Inverse of :func:`rect_params`: vertices ``(K, 4, 2)`` in file order (broadcasting).

    p1->p2 runs along ``theta`` for ``width``; p2->p3 along ``theta + 90 deg`` (image
    coordinates, y down) for ``height``, or along ``theta - 90 deg`` where ``flip``. The
    real files mix both windings (214 vs 256 rectangles of the shared sample); the
    search writes the unflipped one, the synthetic twin both, and crops follow the
    vertex order they are given.
    """
    cx, cy, theta, width, height, flip = np.broadcast_arrays(cx, cy, theta, width, height, flip)
    cx, cy, theta, width, height = (np.asarray(v, dtype=np.float64).reshape(-1)
                                    for v in (cx, cy, theta, width, height))
    half_h = np.where(np.asarray(flip, dtype=bool).reshape(-1), -height / 2, height / 2)
    u = np.stack([np.cos(theta), np.sin(theta)], -1) * (width / 2)[:, None]
    v = np.stack([-np.sin(theta), np.cos(theta)], -1) * half_h[:, None]
    c = np.stack([cx, cy], -1)
    return np.stack([c - u - v, c + u - v, c + u + v, c - u + v], axis=1)


def rect_points(rects, u, v) -> np.ndarray:
    """Points at fraction ``u`` of the way along ``p1->p2`` (the opening) and ``v`` along
    ``p1->p4`` (the plates) of each rectangle: ``p1 + u (p2 - p1) + v (p4 - p1)``.

    ``rects`` ``(N, 4, 2)``; ``u`` and ``v`` broadcast to one grid shape ``G``; returns
    ``(N, *G, 2)``. Where a rectangle's parts lie (the twin's labelling,
    :func:`bnsae.data.twin.rects.grasp_rectangles`; the calibration's
    :func:`bnsae.experiments.calibration.part_coverage`) is read at these points.
    """
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2)
    u, v = (np.asarray(a, dtype=np.float64)[None, ..., None] for a in np.broadcast_arrays(u, v))
    shape = (len(r),) + (1,) * (u.ndim - 2) + (2,)
    p1, p2, p4 = (r[:, k].reshape(shape) for k in (0, 1, 3))
    return p1 + u * (p2 - p1) + v * (p4 - p1)


# --------------------------------------------------------------------------- area
def signed_area(poly) -> np.ndarray:
    """Shoelace signed area of polygons ``(..., V, 2)`` -> ``(...)``: positive when the
    vertices turn from +x towards +y (clockwise on screen, image y pointing down)."""
    p = np.asarray(poly, dtype=np.float64)
    x, y = p[..., 0], p[..., 1]
    return 0.5 * (x * np.roll(y, -1, -1) - np.roll(x, -1, -1) * y).sum(-1)


def polygon_area(poly) -> np.ndarray:
    """Unsigned shoelace area of polygons ``(..., V, 2)`` -> ``(...)``."""
    return np.abs(signed_area(poly))


# --------------------------------------------------------------------------- crop frame
def rect_frames(rects):
    """The crop frame of each rectangle, a proper rotation of the image whatever the file's
    vertex winding (Lenz's ``orientedRGBDRectangle``; docs/method.md s.3, Lenz step 2).

    ``rects`` is a torch tensor ``(N, 4, 2)``. ``ex`` is the unit vector p2->p1 (Lenz
    rotates by ``atan2(y1 - y2, x1 - x2)``), ``ey = (-ex_y, ex_x)`` (his
    ``imPoints * rotMat2D(angle)``: the image's own handedness), width ``w = |p1p2|``,
    height ``h = |p2p3|``, and the origin: the corner on the p2 side with the smaller
    ``ey`` coordinate (p2, or p2 - h ey when p3 lies on the -ey side). Returns
    ``(origin, ex, ey, w, h)``. Written with tensor methods only, so that this module
    needs no torch import.
    """
    p1, p2, p3 = rects[:, 0], rects[:, 1], rects[:, 2]
    u, v = p1 - p2, p3 - p2
    w = u.norm(dim=1).clamp_min(1e-6)                       # torch.norm(p="fro", dim) = linalg.vector_norm
    h = v.norm(dim=1).clamp_min(1e-6)
    ex = u / w[:, None]
    ey = ex.flip(1)                                         # (ex_y, ex_x), a copy ...
    ey[:, 0].neg_()                                         # ... -> (-ex_y, ex_x); no host-to-device constant
    below = (v * ey).sum(1) < 0
    origin = p2 - h.where(below, 0.0)[:, None] * ey
    return origin, ex, ey, w, h


# --------------------------------------------------------------------------- exact IoU
def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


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
    oa = np.sign(signed_area(a))
    ob = np.sign(signed_area(b))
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
    area = np.abs(signed_area(poly))
    return np.where(n >= 3, area, 0.0)


def _pair_iou(a, b, area_a, area_b) -> np.ndarray:
    inter = _pair_intersection_area(a, b)
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def rect_iou(a, b, chunk: int = 200_000) -> np.ndarray:
    """Exact Jaccard index of every pair of convex quadrilaterals: ``(N,4,2), (M,4,2) -> (N,M)``.

    The "IoU > 25%" half of the rectangle metric (docs/method.md s.8). Vectorised
    over all pairs (convex-polygon intersection, no rasterisation), computed in
    float64 in chunks of ``chunk`` pairs. A single rectangle ``(4, 2)`` is
    accepted on either side. Kept over ``shapely.intersection`` on polygon arrays,
    which is 1.3-2.9x slower at the search's shapes (every candidate x the positives).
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
        flat[s:s + chunk] = _pair_iou(a[i], b[j], area_a[i], area_b[j])
    return np.clip(out, 0.0, 1.0)


def paired_iou(a, b, chunk: int = 200_000) -> np.ndarray:
    """Exact Jaccard index of ``a[i]`` with ``b[i]`` only: ``(P,4,2), (P,4,2) -> (P,)``; each
    value equals ``rect_iou(a, b)[i, i]`` bit for bit, without the ``P x P`` table."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4, 2)
    if len(a) != len(b):
        raise ValueError(f"paired_iou needs as many rectangles on each side, not {len(a)} and {len(b)}")
    out = np.zeros(len(a))
    area_a, area_b = polygon_area(a), polygon_area(b)
    for s in range(0, len(a), chunk):
        sl = slice(s, s + chunk)
        out[sl] = _pair_iou(a[sl], b[sl], area_a[sl], area_b[sl])
    return np.clip(out, 0.0, 1.0)
