"""Rectangle IoU, angle difference and the rectangle metric (METHOD.md s.8)."""
import numpy as np
import pytest
from shapely.geometry import Polygon

from bnsae.data.cornell import rects_from_params
from bnsae.metrics import angle_difference, rect_angle, rect_iou, rectangle_metric


def R(cx, cy, deg, w, h):
    return rects_from_params(cx, cy, np.deg2rad(deg), w, h)[0]


def test_identical_is_one_in_either_vertex_order():
    a = R(50, 40, 17, 40, 20)
    assert rect_iou(a, a)[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert rect_iou(a, a[::-1])[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert rect_iou(a, np.roll(a, 1, 0))[0, 0] == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("w,h,deg", [(40, 20, 0), (60, 15, 33), (30, 30, 71)])
def test_rotated_90_about_centre(w, h, deg):
    # the overlap of a w x h rectangle (w >= h) with itself turned 90 degrees is an h x h square
    a, b = R(100, 80, deg, w, h), R(100, 80, deg + 90, w, h)
    assert rect_iou(a, b)[0, 0] == pytest.approx(h * h / (2 * w * h - h * h), abs=1e-12)


def test_shift_by_half_is_one_third_and_disjoint_is_zero():
    a = R(0, 0, 25, 40, 20)
    e = np.array([np.cos(np.deg2rad(25)), np.sin(np.deg2rad(25))])
    assert rect_iou(a, a + 20 * e)[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    assert rect_iou(a, a + 100 * e)[0, 0] == 0.0
    assert rect_iou(a, a + 40 * e)[0, 0] == pytest.approx(0.0, abs=1e-12)   # sharing an edge only


def test_contained_is_area_ratio():
    assert rect_iou(R(0, 0, 10, 40, 20), R(2, 1, 10, 20, 10))[0, 0] == pytest.approx(0.25, abs=1e-12)


def _random_rects(rng, n):
    r = rects_from_params(rng.uniform(0, 80, n), rng.uniform(0, 80, n), rng.uniform(-np.pi, np.pi, n),
                          rng.uniform(3, 60, n), rng.uniform(3, 60, n))
    flip = rng.random(n) < 0.5
    r[flip] = r[flip, ::-1]                 # both handednesses, as in the real files
    return r


def test_matches_shapely_on_random_pairs():
    rng = np.random.default_rng(0)
    a, b = _random_rects(rng, 500), _random_rects(rng, 500)
    b[:50] = a[:50]                         # coincident
    b[50:100] = a[50:100] + rng.uniform(-3, 3, (50, 1, 2))   # nearly so
    ref = np.array([Polygon(p).intersection(Polygon(q)).area / Polygon(p).union(Polygon(q)).area
                    for p, q in zip(a, b)])
    assert (ref > 0).sum() > 150            # enough overlapping pairs to mean something
    full = rect_iou(a, b)                   # (500, 500), all pairs
    assert full.shape == (500, 500)
    assert np.abs(np.diag(full) - ref).max() < 1e-6
    # an off-diagonal block against shapely too
    sub = np.array([[Polygon(p).intersection(Polygon(q)).area / Polygon(p).union(Polygon(q)).area
                     for q in b[:20]] for p in a[:20]])
    assert np.abs(full[:20, :20] - sub).max() < 1e-6


def test_empty_inputs():
    assert rect_iou(np.zeros((0, 4, 2)), R(0, 0, 0, 10, 10)).shape == (0, 1)


def test_angle_difference_modulo_pi():
    d = np.deg2rad
    assert angle_difference(d(10), d(190)) == pytest.approx(0, abs=1e-12)
    assert angle_difference(d(170), d(10)) == pytest.approx(d(20))
    assert angle_difference(d(0), d(90)) == pytest.approx(d(90))
    assert angle_difference(d(-80), d(80)) == pytest.approx(d(20))
    x = np.random.default_rng(1).uniform(-10, 10, (2, 1000))
    v = angle_difference(x[0], x[1])
    assert v.min() >= 0 and v.max() <= np.pi / 2 + 1e-12
    assert rect_angle(R(0, 0, 37, 30, 10))[0] == pytest.approx(d(37))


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
