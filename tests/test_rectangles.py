"""Rectangle geometry (bnsae.rectangles): params <-> vertices, area, angle, crop frames, exact IoU."""
import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from bnsae import rectangles
from bnsae.rectangles import (paired_iou, polygon_area, rect_angle, rect_frames, rect_iou, rect_params,
                              rects_from_params, signed_area)


def R(cx, cy, deg, w, h):
    return rects_from_params(cx, cy, np.deg2rad(deg), w, h)[0]


def _random_rects(rng, n):
    r = rects_from_params(rng.uniform(0, 80, n), rng.uniform(0, 80, n), rng.uniform(-np.pi, np.pi, n),
                          rng.uniform(3, 60, n), rng.uniform(3, 60, n))
    flip = rng.random(n) < 0.5
    r[flip] = r[flip, ::-1]                 # both handednesses, as in the real files
    return r


# --------------------------------------------------------------------------- params <-> vertices
def test_rect_params_hand_values():
    r = np.array([[[10, 20], [40, 20], [40, 30], [10, 30]]], float)   # 30 wide along +x, 10 high
    cx, cy, th, w, h = rect_params(r)
    assert (cx[0], cy[0], th[0], w[0], h[0]) == (25, 25, 0, 30, 10)
    np.testing.assert_allclose(rects_from_params(cx, cy, th, w, h), r)
    r90 = rects_from_params(0, 0, np.pi / 2, 4, 2)
    np.testing.assert_allclose(r90[0], [[1, -2], [1, 2], [-1, 2], [-1, -2]], atol=1e-12)


def test_rect_round_trip_random():
    rng = np.random.default_rng(0)
    p = [rng.uniform(50, 600, 20), rng.uniform(50, 400, 20), rng.uniform(-np.pi, np.pi, 20),
         rng.uniform(5, 90, 20), rng.uniform(5, 90, 20)]
    back = rect_params(rects_from_params(*p))
    for a, b in zip(p, back):
        np.testing.assert_allclose(a, b, atol=1e-9)
    flipped = rect_params(rects_from_params(*p, flip=True))           # the other winding, same five numbers
    for a, b in zip(p, flipped):
        np.testing.assert_allclose(a, b, atol=1e-9)


def test_flip_is_the_other_winding_of_the_same_rectangle():
    a, b = rects_from_params(100, 80, 0.3, 40, 20), rects_from_params(100, 80, 0.3, 40, 20, flip=True)
    np.testing.assert_array_equal(b, a[:, [3, 2, 1, 0]])             # same corners, p2->p3 turned the other way
    assert np.sign(signed_area(a))[0] == -np.sign(signed_area(b))[0]
    both = rects_from_params([100, 100], 80, 0.3, 40, 20, flip=[False, True])   # a flip per rectangle
    np.testing.assert_array_equal(both, np.concatenate([a, b]))


def test_angle_is_the_direction_of_p1_p2():
    assert rect_angle(R(0, 0, 37, 30, 10))[0] == pytest.approx(np.deg2rad(37))
    np.testing.assert_array_equal(rect_params(R(5, 5, -120, 30, 10))[2], rect_angle(R(5, 5, -120, 30, 10)))


def test_area_and_orientation():
    sq = np.array([[0, 0], [2, 0], [2, 3], [0, 3]], float)          # right then down: clockwise on screen
    assert signed_area(sq) == 6.0 and signed_area(sq[::-1]) == -6.0
    assert polygon_area(np.stack([sq, sq[::-1]])).tolist() == [6.0, 6.0]
    rng = np.random.default_rng(4)
    r = _random_rects(rng, 50)
    np.testing.assert_allclose(polygon_area(r), [Polygon(p).area for p in r], rtol=1e-12)


# --------------------------------------------------------------------------- crop frame
def _frames_reference(rects):
    """The crop frame written with torch functions (the features' original formulation)."""
    p1, p2, p3 = rects[:, 0], rects[:, 1], rects[:, 2]
    u, v = p1 - p2, p3 - p2
    w = torch.linalg.vector_norm(u, dim=1).clamp_min(1e-6)
    h = torch.linalg.vector_norm(v, dim=1).clamp_min(1e-6)
    ex = u / w[:, None]
    ey = torch.stack([-ex[:, 1], ex[:, 0]], 1)
    below = (v * ey).sum(1) < 0
    origin = p2 - torch.where(below, h, torch.zeros_like(h))[:, None] * ey
    return origin, ex, ey, w, h


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rect_frames_bit_for_bit_and_a_proper_rotation(dtype):
    r = torch.as_tensor(_random_rects(np.random.default_rng(5), 400), dtype=dtype)
    got = rect_frames(r)
    for a, b in zip(got, _frames_reference(r)):
        assert torch.equal(a, b)
    o, ex, ey, w, h = got
    # the frame spans the rectangle itself in either winding: its four corners are the four vertices
    corners = torch.stack([o, o + w[:, None] * ex, o + h[:, None] * ey, o + w[:, None] * ex + h[:, None] * ey], 1)
    gap = (corners[:, :, None, :] - r[:, None, :, :]).norm(dim=-1).amin(2)          # (N, 4) to the nearest vertex
    assert float(gap.max()) < 1e-3
    _, _, _, width, height = rect_params(r.double().numpy())
    np.testing.assert_allclose(w.double().numpy(), width, rtol=1e-5)
    np.testing.assert_allclose(h.double().numpy(), height, rtol=1e-5)


def test_the_features_crop_frame_is_this_one():
    """One copy of the crop frame: the feature extractor's crop grid and steps import it from here."""
    from bnsae.features import geometry, steps
    assert geometry.rect_frames is rect_frames and steps.rect_frames is rect_frames


# --------------------------------------------------------------------------- exact IoU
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


def test_chunks_and_pairs_are_bit_for_bit_the_full_table():
    rng = np.random.default_rng(2)
    a, b = _random_rects(rng, 120), _random_rects(rng, 40)
    full = rect_iou(a, b)
    np.testing.assert_array_equal(rect_iou(a, b, chunk=333), full)
    k = rng.integers(0, len(b), len(a))
    np.testing.assert_array_equal(paired_iou(a, b[k]), full[np.arange(len(a)), k])
    np.testing.assert_array_equal(paired_iou(a, b[k], chunk=7), full[np.arange(len(a)), k])
    with pytest.raises(ValueError, match="as many"):
        paired_iou(a, b)


def test_empty_inputs():
    assert rect_iou(np.zeros((0, 4, 2)), R(0, 0, 0, 10, 10)).shape == (0, 1)
    assert paired_iou(np.zeros((0, 4, 2)), np.zeros((0, 4, 2))).shape == (0,)


def test_old_names_are_this_module():
    """Callers import the geometry from where it used to live; those names are these functions."""
    from bnsae import detection, metrics
    from bnsae.data import cornell
    assert cornell.rect_params is rect_params and cornell.rects_from_params is rects_from_params
    assert metrics.rect_iou is rect_iou and metrics.rect_angle is rect_angle
    assert metrics.polygon_area is polygon_area
    assert detection.rects_from_params is rects_from_params
    assert rectangles.__name__ == "bnsae.rectangles"


def test_rect_points_by_hand():
    """p1 + u (p2 - p1) + v (p4 - p1), over a grid, for each rectangle, either winding."""
    r = np.array([[[10, 10], [130, 10], [130, 70], [10, 70]],
                  [[0, 0], [0, 4], [-2, 4], [-2, 0]]], float)          # the second: p1->p2 along +y
    u, v = np.meshgrid([0.0, 0.5, 1.0], [0.0, 1.0], indexing="ij")
    p = rectangles.rect_points(r, u, v)
    assert p.shape == (2, 3, 2, 2)
    np.testing.assert_allclose(p[0, :, 0], [[10, 10], [70, 10], [130, 10]])       # v = 0: along p1->p2
    np.testing.assert_allclose(p[0, 2, 1], [130, 70])                             # u = v = 1: p3
    np.testing.assert_allclose(p[1, 1, 1], [-2, 2])                               # halfway up, across to p4
    assert rectangles.rect_points(np.zeros((0, 4, 2)), u, v).shape == (0, 3, 2, 2)
