"""Unit tests of the ``lenz`` feature preset's steps (bnsae.features.lenz): hand-computed values."""
from __future__ import annotations

import numpy as np
import torch

from bnsae.features import lenz
from bnsae import features as fx
from bnsae.config import feature_preset


def _level0(H=60, W=80):
    """Channels d*valid, valid, Y, U, V with Y = column index, U = row index (0-based)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    t = np.stack([np.full_like(xx, 1.0), np.ones_like(xx), xx, yy, np.zeros_like(xx)], -1)
    return torch.as_tensor(t[None])


def test_axis_aligned_crop_reads_file_coordinates_as_one_based_pixels():
    # p2 -> p1 along +x (angle 0): crop = image block; file x 11..40 is array column 10..39
    rect = torch.tensor([[[40.5, 20.5], [10.5, 20.5], [10.5, 35.5], [40.5, 35.5]]])
    crops, assigned, Hc, Wc = lenz._forward_rotate(_level0(), torch.zeros(1, dtype=torch.long), rect)
    assert (int(Hc), int(Wc)) == (15, 30)
    assert bool(assigned[0, :15, :30].all())
    np.testing.assert_array_equal(crops[0, 2, :15, :30].numpy(), np.tile(np.arange(10, 40), (15, 1)))
    np.testing.assert_array_equal(crops[0, 3, :15, :30].numpy(), np.tile(np.arange(20, 35)[:, None], (1, 30)))


def test_rotated_crop_leaves_holes_and_the_option_fills_them():
    rgb = np.random.default_rng(0).integers(0, 255, (96, 128, 3)).astype(np.uint8)
    depth = np.full((96, 128), 1.0, np.float32)
    rect = np.array([[[70.3, 20.2], [40.3, 50.2], [60.3, 70.2], [90.3, 40.2]]], np.float32)   # 45 degrees
    level0, _ = fx.image_channels(rgb, depth, feature_preset("lenz"), None, "cpu")
    _, assigned, Hc, Wc = lenz._forward_rotate(level0.level0, torch.zeros(1, dtype=torch.long), torch.as_tensor(rect))
    inside = assigned[0, :int(Hc), :int(Wc)]
    frac = 1 - float(inside.float().mean())
    assert 0.05 < frac < 0.4                       # a 45-degree forward rotation leaves holes
    keep = fx.raw_rectangle_features(rgb, depth, rect, [0], feature_preset("lenz"), device="cpu")
    fill = fx.raw_rectangle_features(rgb, depth, rect, [0], feature_preset("lenz", lenz_rotation_holes=False),
                                     device="cpu")
    # holes masked in depth by Lenz's code; filled, the flat depth is valid everywhere on the patch
    on = keep.mask[0, 1] > 0.5
    assert float(fill.mask[0, 0][on].min()) > 0.9 > float(keep.mask[0, 0][on].min())
    assert float(fill.x[0, 1][on].mean()) > float(keep.x[0, 1][on].mean())   # zeros pull Y down


def test_imresize_halving_a_ramp_is_the_ramp_at_the_new_centres():
    # Octave/MATLAB imresize, scale 1/2: output k samples the input at 0-based 0.5 + 2k; the
    # antialiased cubic kernel reproduces linear functions away from the border
    L = 48
    M = lenz._imresize_matrix(torch.tensor([float(L)], dtype=torch.float64), torch.tensor([0.5], dtype=torch.float64),
                              torch.tensor([24.0], dtype=torch.float64), torch.tensor([0.0], dtype=torch.float64),
                              24, L)[0]
    out = M @ torch.arange(L, dtype=torch.float64)
    np.testing.assert_allclose(out[2:-2].numpy(), 0.5 + 2 * np.arange(2, 22), atol=1e-9)
    np.testing.assert_allclose(M[2:-2].sum(1).numpy(), 1.0, atol=1e-9)
    eye = lenz._imresize_matrix(torch.tensor([24.0], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64),
                                torch.tensor([24.0], dtype=torch.float64), torch.tensor([0.0], dtype=torch.float64),
                                24, 24)[0]
    np.testing.assert_allclose(eye.numpy(), np.eye(24), atol=1e-12)


def test_padding_places_the_short_side_like_matlab():
    # 30 x 15 crop: 24 x 12 after resizing, rows start at round((24 - 12) / 2) + 1 = 7 (1-based)
    _, _, mask = lenz._imresize_matrices(torch.tensor([15]), torch.tensor([30]), 24, 15, 30)
    rows = mask[0].sum(1).numpy()
    np.testing.assert_array_equal(np.flatnonzero(rows), np.arange(6, 18))


def test_surfnorm_of_a_plane_is_exact_up_to_the_edges():
    H, W = 9, 13
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    z = (3.0 * xx - 2.0 * yy + 0.5 * xx * xx)[None]           # quadratic along x: exact central/edge stencils
    n = lenz._surfnorm(z, torch.tensor([H]), torch.tensor([W]))[0]
    gx, gy = 3.0 + xx, torch.full_like(xx, -2.0)
    ref = torch.stack([-gx, -gy, torch.ones_like(xx)]) / torch.sqrt(gx * gx + gy * gy + 1)
    np.testing.assert_allclose(n.numpy(), ref.numpy(), atol=1e-9)


def test_rectangles_without_pixels_are_fully_masked():
    rgb = np.random.default_rng(0).integers(0, 255, (96, 128, 3)).astype(np.uint8)
    depth = np.ones((96, 128), np.float32)
    rects = np.array([[[200, 200], [180, 200], [180, 220], [200, 220]],          # off the image
                      [[5.2, 5.2], [5.0, 5.2], [5.0, 5.4], [5.2, 5.4]],          # no pixel centre inside
                      [[130, 50], [100, 50], [100, 70], [130, 70]]], np.float32)  # partly off the image
    r = fx.raw_rectangle_features(rgb, depth, rects, np.zeros(3, int), feature_preset("lenz"), device="cpu")
    assert float(r.mask[:2].abs().max()) == 0 and float(r.x[:2].abs().max()) == 0
    # x 100..130, only columns 100..128 exist (W = 128, 1-based): 29 x 21 pixels -> 24 x ceil(21 * 24 / 29) = 18
    assert float(r.mask[2, 1].sum()) == 24 * 18


def test_bnsae_lenz_is_the_preset_module():
    import bnsae.lenz
    assert bnsae.lenz is lenz and bnsae.lenz.extract_lenz is lenz.extract_lenz
