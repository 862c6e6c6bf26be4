"""Grasp-rectangle metrics: exact polygon IoU, angle difference, the rectangle metric.

The *rectangle metric* (Jiang et al. 2011, used by Lenz et al. and by Shao et
al., docs/method.md s.8): a predicted rectangle is correct when, for at least one
positive ground-truth rectangle, (i) the grasp angles differ by at most 30
degrees (angles compared modulo 180 degrees) and (ii) their Jaccard index
(intersection over union) exceeds 25%. Shao et al.'s Tables II and IV report,
per object, the IoU of the top-1 detected rectangle with the best-matching
positive rectangle; :func:`rectangle_metric` returns that as ``best_iou``.

Rectangles follow ``docs/architecture.md``: ``(K, 4, 2)`` arrays of ``(x, y)``
vertices ``p1..p4``; the angle is ``atan2(y2 - y1, x2 - x1)`` (edge p1->p2,
the closing direction). Both vertex handednesses occur in the real files;
everything here works for either. The geometry (exact IoU :func:`rect_iou`,
:func:`rect_angle`, :func:`polygon_area`) lives in :mod:`bnsae.rectangles`.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

# geometry lives in bnsae.rectangles; these names are re-exported here, where callers import them
from .rectangles import paired_iou, polygon_area, rect_angle, rect_iou  # noqa: F401

ANGLE_TOL_DEG = 30.0     # the rectangle metric: angle within 30 degrees ...
IOU_THRESH = 0.25        # ... and Jaccard index above 25% (Jiang et al. 2011)


# --------------------------------------------------------------------------- angles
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
    iou = paired_iou(p, r[k])                                               # each against its own
    return _passes(iou, angle_difference(rect_angle(p), rect_angle(r)[k]), angle_tol_deg, iou_thresh)


def rectangle_metric(pred, gt_pos, angle_tol_deg: float = ANGLE_TOL_DEG, iou_thresh: float = IOU_THRESH) -> RectangleMatch:
    """The rectangle metric of docs/method.md s.8 for one or many predicted rectangles.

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


def ranked_figures(rects, gt_pos, k: int = 5, angle_tol_deg: float = ANGLE_TOL_DEG,
                   iou_thresh: float = IOU_THRESH) -> dict:
    """One image's detection figures of ranked rectangles ``rects (N, 4, 2)`` (best first) against
    its positives, by :func:`rectangle_metric`: ``correct`` (the top-1 passes), ``top5`` (one of
    the best ``k`` passes), ``oracle`` (one of all ``N`` does: the search's ceiling), ``best_iou``
    (the top-1's, Tables II and IV) and ``first_correct_rank`` (0-based rank of the first that
    passes, -1 when none does). No rectangles: nothing passes and ``best_iou`` is 0."""
    if len(rects) == 0:
        return {"correct": False, "top5": False, "oracle": False, "best_iou": 0.0, "first_correct_rank": -1}
    ok, iou = rectangle_metric(np.asarray(rects), gt_pos, angle_tol_deg=angle_tol_deg, iou_thresh=iou_thresh)
    ok = np.asarray(ok, bool)
    return {"correct": bool(ok[0]), "top5": bool(ok[:k].any()), "oracle": bool(ok.any()),
            "best_iou": float(iou[0]), "first_correct_rank": int(np.argmax(ok)) if ok.any() else -1}
