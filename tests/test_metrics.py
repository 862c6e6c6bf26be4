"""Angle difference and the rectangle metric (docs/method.md s.8); the IoU itself is
tests/test_rectangles.py."""
import numpy as np
import pytest

from bnsae.metrics import angle_difference, rectangle_metric
from bnsae.rectangles import rect_angle, rect_iou, rects_from_params


def R(cx, cy, deg, w, h):
    return rects_from_params(cx, cy, np.deg2rad(deg), w, h)[0]


def test_angle_difference_modulo_pi():
    d = np.deg2rad
    assert angle_difference(d(10), d(190)) == pytest.approx(0, abs=1e-12)
    assert angle_difference(d(170), d(10)) == pytest.approx(d(20))
    assert angle_difference(d(0), d(90)) == pytest.approx(d(90))
    assert angle_difference(d(-80), d(80)) == pytest.approx(d(20))
    x = np.random.default_rng(1).uniform(-10, 10, (2, 1000))
    v = angle_difference(x[0], x[1])
    assert v.min() >= 0 and v.max() <= np.pi / 2 + 1e-12


def test_rectangle_metric_angle_and_iou_conditions():
    gt = R(100, 100, 0, 40, 20)[None]
    # same place, 20 degrees off: IoU well above 25% and within 30 degrees -> correct
    ok, iou = rectangle_metric(R(100, 100, 20, 40, 20), gt)
    assert ok is True and 0.25 < iou < 1
    # same place, 40 degrees off: best_iou still reported, but not correct
    ok, iou40 = rectangle_metric(R(100, 100, 40, 40, 20), gt)
    assert ok is False and iou40 > 0.25
    # 180 degrees is the same grasp
    assert rectangle_metric(R(100, 100, 180, 40, 20), gt).correct
    # IoU 1/3 passes, IoU 1/5 (shift by 2/3 of the width) fails
    assert rectangle_metric(R(120, 100, 0, 40, 20), gt).correct
    ok, iou = rectangle_metric(R(100 + 40 * 2 / 3, 100, 0, 40, 20), gt)
    assert ok is False and iou == pytest.approx(0.2, abs=1e-9)


def test_rectangle_metric_any_positive_and_batch():
    gt = np.stack([R(100, 100, 0, 40, 20), R(300, 100, 90, 40, 20)])
    preds = np.stack([R(300, 100, 80, 40, 20), R(100, 100, 90, 40, 20), R(500, 500, 0, 10, 10)])
    m = rectangle_metric(preds, gt)
    assert m.correct.tolist() == [True, False, False]
    # best_iou is the largest over all positives, ignoring the angle
    assert m.best_iou[1] == pytest.approx(20 * 20 / (2 * 800 - 400))
    assert m.best_iou[2] == 0.0
    ok, iou = rectangle_metric(preds[0], np.zeros((0, 4, 2)))
    assert ok is False and np.isnan(iou)


def test_paired_rectangle_metric_judges_each_against_its_own_reference():
    from bnsae.metrics import paired_rectangle_metric, rectangle_metric
    a = rects_from_params(np.array([100.0]), np.array([100.0]), np.array([0.0]), np.array([40.0]), np.array([20.0]))
    b = rects_from_params(np.array([300.0]), np.array([300.0]), np.array([0.0]), np.array([40.0]), np.array([20.0]))
    ref = np.concatenate([a, b])
    pred = np.concatenate([a, a, b])              # a vs a passes, a vs b fails (no overlap), b vs b passes
    out = paired_rectangle_metric(pred, ref, [0, 1, 1])
    np.testing.assert_array_equal(out, [True, False, True])
    assert rectangle_metric(pred, ref).correct.all()          # against every reference all three pass
    turned = rects_from_params(np.array([100.0]), np.array([100.0]), np.array([np.pi / 4]), np.array([40.0]),
                               np.array([20.0]))
    assert not paired_rectangle_metric(turned, a, [0])[0]     # 45 degrees off
    with pytest.raises(ValueError, match="reference indices"):
        paired_rectangle_metric(pred, ref, [0])


def test_paired_rectangle_metric_is_the_full_tables_own_pairs():
    from bnsae.metrics import ANGLE_TOL_DEG, IOU_THRESH, angle_difference, paired_rectangle_metric
    rng = np.random.default_rng(7)
    ref = rects_from_params(rng.uniform(80, 120, 30), rng.uniform(80, 120, 30), rng.uniform(-3, 3, 30),
                            rng.uniform(20, 60, 30), rng.uniform(10, 40, 30))
    k = rng.integers(0, 30, 400)
    pred = ref[k] + rng.normal(0, 6, (400, 1, 2))                     # shifted copies
    pred[::3] = pred[::3, [1, 2, 3, 0]]                               # some turned by 90 degrees
    i = np.arange(400)
    iou = rect_iou(pred, ref)[i, k]
    want = ((angle_difference(rect_angle(pred), rect_angle(ref)[k]) <= np.deg2rad(ANGLE_TOL_DEG) + 1e-9)
            & (iou > IOU_THRESH))
    got = paired_rectangle_metric(pred, ref, k)
    np.testing.assert_array_equal(got, want)
    assert 0 < got.sum() < len(got)


def test_ranked_figures_of_one_image():
    from bnsae.metrics import ranked_figures
    from bnsae.rectangles import rects_from_params
    pos = rects_from_params(50.0, 50.0, 0.0, 40.0, 20.0)
    far = rects_from_params(200.0, 200.0, 0.0, 40.0, 20.0)
    turned = rects_from_params(50.0, 50.0, np.deg2rad(40.0), 40.0, 20.0)    # overlaps, 40 degrees off
    ranked = np.concatenate([far, far, turned, pos])                         # the first that passes: rank 3
    f = ranked_figures(ranked, pos)
    assert f == {"correct": False, "top5": True, "oracle": True, "best_iou": 0.0, "first_correct_rank": 3}
    assert ranked_figures(ranked, pos, k=3)["top5"] is False                  # the best 3 miss
    assert ranked_figures(ranked, pos, angle_tol_deg=45.0)["first_correct_rank"] == 2
    assert ranked_figures(pos, pos)["correct"] and ranked_figures(pos, pos)["best_iou"] == 1.0
    assert ranked_figures(np.zeros((0, 4, 2)), pos) == {"correct": False, "top5": False, "oracle": False,
                                                         "best_iou": 0.0, "first_correct_rank": -1}
