"""Tests of bnsae.features: Lenz's rectangle features (docs/method.md s.3 steps 1-9).

The batched steps are compared with the per-rectangle oracles of ``tests/feature_oracles.py``."""
from __future__ import annotations

import dataclasses

import feature_oracles as oracle
import numpy as np
import pytest
import torch

from bnsae import features as fx
from bnsae.config import CHANNELS, FeatureConfig

CFG = FeatureConfig(remove_table_plane=False)   # the core pipeline; the table option is tested on its own


def _coord_image(H=60, W=80):
    """Channel 0 = x (column), channel 1 = y (row): bilinear crops of it are exact."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    return torch.as_tensor(np.stack([xx, yy])[None])


def test_names_the_project_imports_stay_importable():
    """Every name bnsae, the notebooks, tests and benchmarks import from ``bnsae.features``."""
    names = ["CHANNELS", "FeatureSet", "FeatureWhitener", "PATCH_SYMMETRIES", "RawFeatures",
             "VERTEX_ORDERS", "YUV_MATRIX", "YUV_SCALE", "casewise_depth_whiten", "channel_slice", "crop_rectangles",
             "dataset_features", "fill_holes", "fit_table_surface", "flip_features", "image_raw_features",
             "image_rectangle_features", "image_symmetric_inputs", "network_input", "patch_normals", "prepare_inputs",
             "raw_rectangle_features", "rectangles_features", "remove_depth_outliers", "scaled_mask", "transform_patch",
             "binarize", "open3d_normal_image", "rgb_to_yuv", "HALF_TURN"]
    assert [n for n in names if not hasattr(fx, n)] == []
    assert set(fx.__all__) <= set(dir(fx))


# --------------------------------------------------------------------------- step 2: crop
@pytest.mark.parametrize("oversample", [1, 2])
def test_crop_axis_aligned_rectangle_is_exact(oversample):
    img = _coord_image()
    # p2=(10,20) -> p1=(58,20): crop x along +x, width 48; p2 -> p3 = (10,44): height 24 along +y
    rect = torch.tensor([[[58., 20.], [10., 20.], [10., 44.], [58., 44.]]])
    crops, inside = fx.crop_rectangles(img, rect, torch.tensor([0]), 24, keep_aspect=True,
                                       oversample=oversample)
    assert crops.shape == (1, 2, 24, 24) and inside.shape == (1, 1, 24, 24)
    j = np.arange(24)
    # 2 image px per crop px; long side (x) fills 24 columns, short side rows 6..17 (centred)
    rows = slice(6, 18)
    np.testing.assert_allclose(crops[0, 0, rows].numpy(), np.tile(11 + 2 * j, (12, 1)), atol=1e-3)
    np.testing.assert_allclose(crops[0, 1, rows].numpy(), np.tile((21 + 2 * np.arange(12))[:, None], (1, 24)),
                               atol=1e-3)
    expected_inside = np.zeros((24, 24))
    expected_inside[rows] = 1
    np.testing.assert_allclose(inside[0, 0].numpy(), expected_inside)
    assert float(crops[0, :, :6].abs().max()) == 0.0          # zero padding


def test_crop_rotated_90_degrees_follows_lenz_frame():
    img = _coord_image()
    # p2=(50,58) -> p1=(50,10): crop x runs along -y image; ey = (-ex_y, ex_x) = +x image;
    # p3=(26,58) lies on the -ey side, so the origin is p2 - 24 ey = (26,58)
    rect = torch.tensor([[[50., 10.], [50., 58.], [26., 58.], [26., 10.]]])
    crops, inside = fx.crop_rectangles(img, rect, torch.tensor([0]), 24)
    j = np.arange(24)
    i = np.arange(6, 18)
    cx = (j + 0.5) * 2                     # crop-frame coordinates from the origin, image px
    cy = (i + 0.5) * 2 - 12
    np.testing.assert_allclose(crops[0, 0, 6:18].numpy(), np.tile((26 + cy)[:, None], (1, 24)), atol=1e-3)
    np.testing.assert_allclose(crops[0, 1, 6:18].numpy(), np.tile(58 - cx, (12, 1)), atol=1e-3)
    assert inside[0, 0, 6:18].min() == 1 and inside[0, 0, :6].max() == 0


@pytest.mark.parametrize("preset", ["default", "lenz"])
def test_both_windings_of_a_rectangle_give_identical_features(preset):
    """The same rectangle written clockwise and anticlockwise (the file lists both kinds)
    gives the same patch: every crop is a rotation of the image, never a mirror image."""
    from bnsae.config import feature_preset
    cfg = feature_preset(preset, remove_table_plane=False)
    rgb, depth = _scene()
    # p1-p2 is one plate; p4-p3 = p1-p2 exactly, so the reversed list is the same rectangle
    # (dyadic offsets: no pixel centre lies exactly on an edge, where Lenz's inside test
    # would depend on float rounding)
    a = np.array([[[80., 30.], [40., 50.], [50., 70.], [90., 50.]]], dtype=np.float32) + np.float32([0.375, 0.125])
    b = a[:, ::-1].copy()                                    # other winding, same rectangle
    ra = fx.raw_rectangle_features(rgb, depth, a, np.zeros(1), cfg, device="cpu")
    rb = fx.raw_rectangle_features(rgb, depth, b, np.zeros(1), cfg, device="cpu")
    np.testing.assert_allclose(ra.x.numpy(), rb.x.numpy(), atol=1e-5)
    np.testing.assert_allclose(ra.mask.numpy(), rb.mask.numpy(), atol=1e-6)
    # the mirror image would differ: the patch is not left-right symmetric
    assert np.abs(ra.x.numpy()[0, 1] - ra.x.numpy()[0, 1, :, ::-1]).max() > 0.05


def test_crop_batches_images_without_mixing_them():
    a = _coord_image()
    b = a + 1000.0                         # second image: same layout, offset values
    imgs = torch.cat([a, b])
    rect = torch.tensor([[[1., 1.], [40., 1.], [40., 59.5], [1., 59.5]]] * 2)   # touches the bottom edge
    crops, _ = fx.crop_rectangles(imgs, rect, torch.tensor([1, 0]), 16, keep_aspect=False)
    assert torch.allclose(crops[0] - 1000.0, crops[1], atol=1e-2)


def test_crop_outside_image_is_masked():
    img = _coord_image()
    rect = torch.tensor([[[100., 10.], [60., 10.], [60., 30.], [100., 30.]]])   # right half off-image
    _, inside = fx.crop_rectangles(img, rect, torch.tensor([0]), 20, keep_aspect=False)
    cols = inside[0, 0].mean(0).numpy()
    assert cols[:9].min() == 1 and cols[11:].max() == 0


@pytest.mark.parametrize("keep_aspect", [True, False])
def test_crop_grid_samples_where_the_oracle_does(keep_aspect):
    """The batched crop grid (frame, keep-aspect scale, mip level, clamping, off-image flag) gives
    the samples of the one-rectangle oracle, for rectangles of all sizes, some off the image."""
    rng = np.random.default_rng(4)
    H, W = 60, 80
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.stack([np.sin(xx / 5.0) + np.cos(yy / 7.0), 0.01 * xx * yy, rng.random((H, W))], -1).astype(np.float32)
    rects = _random_rects(40, H, W, seed=2, lo=2.0, hi=70.0, margin=-8.0)
    atlas = fx.Atlas(torch.as_tensor(img)[None], levels=3, channels_last=True)
    grid, inside, sx, sy = fx.crop_grid(atlas, torch.as_tensor(rects), torch.zeros(40, dtype=torch.long), 24,
                                        keep_aspect)
    crops = fx.geometry.sample(atlas, grid).transpose(0, 1).numpy()
    for r in range(len(rects)):
        want, want_in, wsx, wsy = oracle.crop(img, rects[r], 24, levels=3, keep_aspect=keep_aspect)
        np.testing.assert_array_equal(inside[r].numpy(), want_in)
        np.testing.assert_allclose([float(sx[r]), float(sy[r])], [wsx, wsy], rtol=1e-5)
        np.testing.assert_allclose(crops[r], want, atol=2e-4)


# --------------------------------------------------------------------------- steps 3-6
def _scene(H=96, W=128, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    rgb = np.stack([(xx * 2) % 256, (yy * 3) % 256, (xx + yy) % 256], -1).astype(np.uint8)
    rgb = np.clip(rgb.astype(int) + rng.integers(-20, 20, rgb.shape), 0, 255).astype(np.uint8)
    depth = (1.0 + 0.002 * xx + 0.001 * yy + 0.03 * np.exp(-((xx - 60) ** 2 + (yy - 50) ** 2) / 200)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = 0.0           # holes
    return rgb, depth


def _random_rects(n, H, W, seed=1, lo=8.0, hi=40.0, margin=30.0):
    from bnsae.data.cornell import rects_from_params
    rng = np.random.default_rng(seed)
    return rects_from_params(rng.uniform(margin, W - margin, n), rng.uniform(margin, H - margin, n),
                             rng.uniform(0, np.pi, n), rng.uniform(1.5 * lo, hi, n),
                             rng.uniform(lo, 0.75 * hi, n)).astype(np.float32)


def test_features_invariant_to_rotating_image_and_rectangle_by_90_degrees():
    rgb, depth = _scene()
    H, W = depth.shape
    rects = _random_rects(40, H, W)
    a = fx.raw_rectangle_features(rgb[None], depth[None], rects, np.zeros(40, int), CFG, device="cpu")
    # np.rot90 (counter-clockwise): old pixel (x, y) -> new (y, W-1-x)
    rects_r = np.stack([rects[..., 1], W - 1 - rects[..., 0]], -1)
    b = fx.raw_rectangle_features(np.rot90(rgb).copy()[None], np.rot90(depth).copy()[None], rects_r,
                                  np.zeros(40, int), CFG, device="cpu")
    np.testing.assert_allclose(a.mask.numpy(), b.mask.numpy(), atol=1e-4)
    diff = np.abs(a.x.numpy() - b.x.numpy())
    assert diff.max() < 2e-3 and diff.mean() < 1e-5          # exact up to float32 rounding
    # and the normals are not trivially constant: the bump and the slope show up
    assert float(a.x[:, 4].std()) > 0.05


def test_yuv_matches_hand_computed_values():
    rgb = np.zeros((1, 40, 60, 3), np.uint8)
    rgb[...] = (200, 100, 50)
    depth = np.ones((1, 40, 60), np.float32)
    rect = np.array([[[10, 10], [40, 10], [40, 30], [10, 30]]], np.float32)
    raw = fx.raw_rectangle_features(rgb, depth, rect, [0], CFG, device="cpu")
    y = (0.3 * 200 + 0.5881 * 100 + 0.1118 * 50) / 255
    u = (-0.15 * 200 - 0.2941 * 100 + 0.3882 * 50) / 128
    v = (0.35 * 200 - 0.2941 * 100 - 0.0559 * 50) / 128
    full = raw.mask[0, 1] == 1
    assert full.sum() > 200                                   # colour mask covers the rectangle
    for c, want in zip((1, 2, 3), (y, u, v)):
        np.testing.assert_allclose(raw.x[0, c][full].numpy(), want, atol=1e-5)
    assert float(raw.mask[0, 1][:3].max()) == 0.0             # padding rows masked


def test_rgb_to_yuv_is_what_the_atlas_holds():
    """Step 5 is rgb_to_yuv, run once per image into the atlas the crops sample."""
    rgb, depth = _scene()
    np.testing.assert_allclose(fx.rgb_to_yuv(rgb).numpy(), oracle.rgb_to_yuv(rgb), atol=1e-6)
    atlas, _ = fx.image_channels(rgb, depth, CFG, None, torch.device("cpu"))
    np.testing.assert_array_equal(atlas.level0[0, ..., 2:5].numpy(), fx.rgb_to_yuv(rgb).numpy())


def test_outlier_removal_masks_a_spike_and_removes_the_mean():
    rng = np.random.default_rng(0)
    d = 1.0 + 0.001 * rng.standard_normal((2, 1, 24, 24))
    d[0, 0, 5, 7] = 1.5                                      # spike
    m = np.ones_like(d)
    dc, mc = fx.remove_depth_outliers(torch.tensor(d), torch.tensor(m), sigma=4.0, passes=2)   # in place
    assert mc[0, 0, 5, 7] == 0 and mc[0].sum() >= 24 * 24 - 3
    assert mc[1].sum() >= 24 * 24 - 2                         # noise alone is (almost) all kept
    kept = dc[0, 0][mc[0, 0] > 0]
    assert abs(float(kept.mean())) < 1e-9 and float(kept.abs().max()) < 0.01
    for r in range(2):
        want, want_m = oracle.remove_depth_outliers(d[r, 0], m[r, 0] > 0)
        np.testing.assert_array_equal(mc[r, 0].numpy() > 0, want_m)
        np.testing.assert_allclose(dc[r, 0].numpy(), want, atol=1e-12)


def test_spike_in_depth_image_is_masked_in_features():
    rgb = np.full((1, 48, 64, 3), 128, np.uint8)
    depth = np.ones((1, 48, 64), np.float32)
    depth[0, 22:25, 30:33] = 0.5                             # 3x3 spike towards the camera
    rect = np.array([[[8, 8], [56, 8], [56, 40], [8, 40]]], np.float32)
    raw = fx.raw_rectangle_features(rgb, depth, rect, [0], CFG, device="cpu")
    md = raw.mask[0, 0].numpy()
    assert md.min() < 0.5                                     # spike masked
    assert (md > 0.75).sum() > 0.9 * (raw.mask[0, 1].numpy() > 0.75).sum()
    # filled depth near the spike is close to the flat table (mean removed): no 0.5 m hole
    assert float(raw.x[0, 0].abs().max()) < 0.05


def test_fill_holes_interpolates_a_ramp():
    yy, xx = np.mgrid[0:24, 0:24].astype(np.float64)
    d = torch.tensor(0.01 * xx + 0.02 * yy)[None, None]
    m = torch.ones_like(d)
    m[..., 8:14, 9:15] = 0
    f = fx.fill_holes(torch.cat([d * m, m], 1))[:, None]
    err = (f - d)[..., 8:14, 9:15].abs().max()
    assert err < 0.03                                          # ramp spans 0.7 m
    assert torch.equal(f[m > 0], d[m > 0])


def test_open3d_normals_are_rotated_into_the_crop_frame():
    pytest.importorskip("open3d")
    H, W, f = 64, 80, 400.0                                  # ~2.5 mm pixel spacing, as Cornell
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    rx, ry = (xx - W / 2) / f, (yy - H / 2) / f
    z = 1.0 / (1.0 - 0.2 * rx)                                # plane z = 1 + 0.2 X
    pts = np.stack([rx * z, ry * z, z], -1).astype(np.float32)
    cfg = dataclasses.replace(CFG, normals="open3d")
    rgb = np.zeros((1, H, W, 3), np.uint8)
    rects = np.array([[[20, 20], [50, 20], [50, 40], [20, 40]],     # axis-aligned: crop x = p2->p1 = -x image
                      [[40, 15], [40, 45], [20, 45], [20, 15]]],    # crop x = -y image, crop y = +x image
                     np.float32)
    raw = fx.raw_rectangle_features(rgb, z[None].astype(np.float32), rects, [0, 0], cfg, points=[pts], device="cpu")
    inside = raw.mask[:, 1] == 1
    n = np.array([-0.2, 0.0, 1.0]) / np.hypot(0.2, 1.0)      # away from the camera
    got0 = [float(raw.x[0, 4 + c][inside[0]].mean()) for c in range(3)]
    got1 = [float(raw.x[1, 4 + c][inside[1]].mean()) for c in range(3)]
    np.testing.assert_allclose(got0, [-n[0], 0.0, n[2]], atol=0.02)
    np.testing.assert_allclose(got1, [0.0, n[0], n[2]], atol=0.02)


def test_patch_normals_sign_and_units():
    # depth rising 1 mm per image pixel along x: n = (-1, 0, 1)/sqrt(2) in mm-per-pixel units
    z = torch.arange(24, dtype=torch.float64).repeat(24, 1)[None, None] * 0.002   # 2 mm per crop px
    n = fx.patch_normals(z, torch.tensor([2.0]), torch.tensor([2.0]))            # 2 image px per crop px
    np.testing.assert_allclose(n[0, :, 5, 5].numpy(), np.array([-1, 0, 1]) / np.sqrt(2), atol=1e-9)
    bump = torch.tensor(np.random.default_rng(1).normal(0, 0.003, (3, 24, 24)))
    got = fx.patch_normals(bump, torch.tensor([1.5, 2.0, 3.0]), torch.tensor([0.5, 2.0, 1.0]))
    for r, (sx, sy) in enumerate([(1.5, 0.5), (2.0, 2.0), (3.0, 1.0)]):
        np.testing.assert_allclose(got[r].numpy(), oracle.patch_normals(bump[r].numpy(), sx, sy), atol=1e-12)


def test_table_surface_fit_ignores_the_object():
    H, W = 120, 160
    yy, xx = np.mgrid[0:H, 0:W]
    x, y = (xx - W / 2) / W, (yy - H / 2) / H
    table = (1.2 + 0.3 * y + 0.05 * x + 0.1 * y * y).astype(np.float32)
    depth = table.copy()
    depth[50:70, 70:95] -= 0.08                                 # an object, closer than the table
    fit = fx.fit_table_surface(depth)
    assert np.abs(fit - table).max() < 1e-3


def test_table_plane_option_changes_only_depth_derived_channels():
    rgb, depth = _scene()
    rects = _random_rects(10, *depth.shape)
    a = fx.raw_rectangle_features(rgb[None], depth[None], rects, np.zeros(10, int), CFG, device="cpu")
    b = fx.raw_rectangle_features(rgb[None], depth[None], rects, np.zeros(10, int),
                                  dataclasses.replace(CFG, remove_table_plane=True), device="cpu")
    assert torch.allclose(a.x[:, 1:4], b.x[:, 1:4])
    assert not torch.allclose(a.x[:, 4:], b.x[:, 4:], atol=1e-3)   # slope removed from the normals


# --------------------------------------------------------------------------- steps 7-9
def test_casewise_depth_whitening_and_std_floor():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((3, 4032)).astype(np.float32)
    x[0, :576] = 5.0 + 0.05 * rng.standard_normal(576)        # std 50 mm
    x[1, :576] = 2.0 + 0.001 * rng.standard_normal(576)       # std 1 mm -> floor 10 mm
    mask = np.ones_like(x)
    mask[0, :100] = 0.5                                       # below 0.75: not used
    x[0, :100] = 100.0
    w = fx.casewise_depth_whiten(x, mask, CFG)
    d0 = w[0, 100:576]
    assert abs(d0.mean()) < 1e-4 and abs(d0.std() - 1) < 0.05
    assert 0.05 < w[1, :576].std() < 0.15                     # 1 mm / 10 mm
    np.testing.assert_array_equal(w[:, 576:], x[:, 576:])
    wt = fx.casewise_depth_whiten(torch.tensor(x), torch.tensor(mask), CFG)
    np.testing.assert_array_equal(wt.numpy(), w)               # numpy and torch: one computation
    inplace = torch.tensor(x)
    assert fx.casewise_depth_whiten(inplace, torch.tensor(mask), CFG, out=inplace) is inplace
    np.testing.assert_array_equal(inplace.numpy(), w)


def _fake_set(n, seed, shift=0.0):
    rng = np.random.default_rng(seed)
    x = (rng.standard_normal((n, 4032)) * np.repeat(np.arange(1, 8), 576) + shift).astype(np.float32)
    mask = (rng.random((n, 4032)) * 1.3).clip(0, 1).astype(np.float32)
    return x, mask


def test_whitener_uses_training_statistics_only():
    xtr, mtr = _fake_set(200, 0)
    xte, mte = _fake_set(50, 1, shift=3.0)
    w = fx.FeatureWhitener().fit(xtr, mtr)
    assert w.mean_.shape == (4032,) and w.scale_.shape == (7,)
    np.testing.assert_allclose(w.scale_, np.arange(1, 8), rtol=0.05)
    t1 = w.transform(xte, mte)
    xte2 = xte.copy()
    xte2[10:] += 100.0                                        # other test rows change ...
    t2 = w.transform(xte2, mte)
    np.testing.assert_array_equal(t1[:10], t2[:10])           # ... row 0-9 unaffected
    assert not np.allclose(t1[10:], t2[10:])
    assert np.all(t1[mte <= 0.75] == 0) and np.any(t1[mte > 0.75] != 0)
    w_all = fx.FeatureWhitener().fit(np.concatenate([xtr, xte]), np.concatenate([mtr, mte]))
    assert not np.allclose(w_all.mean_, w.mean_, atol=0.1)
    # torch input gives the same numbers
    np.testing.assert_allclose(w.transform(torch.tensor(xte), torch.tensor(mte)).numpy(), t1, atol=1e-5)


def test_whitener_save_load_round_trip(tmp_path):
    xtr, mtr = _fake_set(30, 0)
    w = fx.FeatureWhitener(mask_threshold=0.7).fit(xtr, mtr)
    p = tmp_path / "white.npz"
    w.save(p)
    w2 = fx.FeatureWhitener.load(p)
    assert w2.mask_threshold == 0.7
    np.testing.assert_array_equal(w2.mean_, w.mean_)
    np.testing.assert_array_equal(w2.scale_, w.scale_)
    np.testing.assert_array_equal(w2.transform(xtr, mtr), w.transform(xtr, mtr))
    w3 = fx.FeatureWhitener.from_state_dict(w.state_dict())
    np.testing.assert_array_equal(w3.transform(xtr, mtr), w.transform(xtr, mtr))
    with pytest.raises(RuntimeError):
        fx.FeatureWhitener().transform(xtr, mtr)


def test_scaled_mask_and_network_input():
    mask = np.zeros((2, 4032), np.float32)
    mask[0] = 1.0                                              # fully visible: scale 1
    mask[1, :288] = 0.9                                        # D half visible (0.5 < 0.6): / 0.6
    mask[1, 576:576 + 500] = 0.8                               # Y 500/576 visible
    mask[1, 1152:1152 + 100] = 0.7                             # U below threshold: 0
    s = fx.scaled_mask(mask, CFG)
    np.testing.assert_allclose(s[0], 1.0)
    np.testing.assert_allclose(s[1, :288], 1 / 0.6, rtol=1e-6)
    np.testing.assert_allclose(s[1, 576:1076], 576 / 500, rtol=1e-6)
    assert s[1, 1152:].max() == 0 and s[1, 288:576].max() == 0
    x = np.full((2, 4032), 2.0, np.float32)
    np.testing.assert_allclose(fx.network_input(x, mask, CFG), 2.0 * s)


def test_flatten_order_matches_lenz_graspmodes24(real_root):
    """graspModes24.mat labels each of the 4032 entries 1..7; the 7 blocks of 576 are
    contiguous, in the order D, Y, U, V, Nx, Ny, Nz, which is our flatten order."""
    from scipy.io import loadmat
    modes = loadmat(real_root / "lenz" / "graspModes24.mat")["trainModes"].ravel()
    assert modes.shape == (4032,)
    assert np.all(np.diff(modes.astype(int)) >= 0)            # contiguous, increasing blocks
    for c, name in enumerate(CHANNELS):
        assert np.all(modes[fx.channel_slice(name)] == c + 1)
    # our (N,7,24,24) -> (N,4032) flatten puts channel c in exactly that block, row-major
    raw = fx.RawFeatures(torch.arange(7.)[None, :, None, None].expand(1, 7, 24, 24).clone(),
                         torch.ones(1, 7, 24, 24))
    flat = raw.flat()[0][0].numpy()
    np.testing.assert_array_equal(flat + 1, modes)
    t = torch.zeros(1, 7, 24, 24)
    t[0, 2, 3, 5] = 1
    assert int(torch.nonzero(fx.RawFeatures(t, t).flat()[0][0])) == 2 * 576 + 3 * 24 + 5


# --------------------------------------------------------------------------- real data
def test_real_sample_features(real_ds, tmp_path, monkeypatch):
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))
    fs = fx.dataset_features(real_ds, CFG, device="cpu", progress=False)
    assert fs.x.shape == (470, 4032) and fs.mask.shape == (470, 4032)
    assert fs.x.dtype == np.float32
    assert np.isfinite(fs.x).all() and np.isfinite(fs.mask).all()
    assert fs.mask.min() >= 0 and fs.mask.max() <= 1
    assert fs.skipped == 0
    assert int(fs.y.sum()) == 295 and len(np.unique(fs.image_ids)) == 61
    np.testing.assert_allclose(fs.rects, real_ds.all_rects(), atol=1e-4)
    # cached: a second call reads the same arrays back from BNSAE_HOME
    assert list((tmp_path / "data" / "cache" / "features").glob("*.npz"))
    fs2 = fx.dataset_features(real_ds, CFG, device="cpu", progress=False)
    np.testing.assert_array_equal(fs2.x, fs.x)

    # train/test inputs; whitener from train only; detection path gives the same numbers
    tr = np.isin(fs.image_ids, np.unique(fs.image_ids)[:45])
    xtr, mtr, xte, mte, w = fx.prepare_inputs(fs.subset(np.where(tr)[0]), fs.subset(np.where(~tr)[0]), CFG)
    assert xtr.shape == (tr.sum(), 4032) and xte.shape == ((~tr).sum(), 4032)
    assert np.isfinite(xtr).all() and np.isfinite(xte).all()
    rec = real_ds.records[-1]
    rows = np.where(fs.image_ids == rec.image_id)[0]
    xi = fx.image_rectangle_features(real_ds.load_rgb(rec), real_ds.load_depth(rec), fs.rects[rows], w, CFG,
                                     device="cpu")
    sub = fs.subset(rows)
    ref = fx.network_input(w.transform(sub.x, sub.mask), sub.mask, CFG)
    np.testing.assert_allclose(xi.numpy(), ref, atol=1e-4)


def test_images_without_depth_are_counted_not_dropped_silently(real_ds, tmp_path, monkeypatch):
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))
    sub = real_ds.subset([r.image_id for r in real_ds.records[:3]])
    rec = sub.records[1]
    sub.records[1] = dataclasses.replace(rec, depth_path=None, pcd_path=None)
    fs = fx.dataset_features(sub, CFG, device="cpu", cache=False, progress=False)
    assert fs.skipped == 1 and list(fs.skipped_ids) == [rec.image_id]
    assert rec.image_id not in set(fs.image_ids)
    assert len(fs) == sum(len(r.pos) + len(r.neg) for r in sub.records) - len(rec.pos) - len(rec.neg)


# --------------------------------------------------------------------------- the batched path vs the oracles
def test_fill_holes_linear_maps_equal_the_pooled_pyramid_and_the_oracle():
    rng = np.random.default_rng(3)
    d = torch.tensor(rng.standard_normal((6, 1, 24, 24)), dtype=torch.float32)
    m = torch.tensor(rng.random((6, 1, 24, 24)) > 0.4, dtype=torch.float32)
    m[1] = 0                                                  # all empty -> 0
    m[2, :, :12] = 0                                          # a large hole (half the patch)
    dm = torch.cat([d * m, m], 1)
    fast = fx.fill_holes(dm, linear_maps=True)                # the default preset's evaluation
    pooled = fx.fill_holes(dm, linear_maps=False)             # the lenz preset's (any patch size)
    np.testing.assert_allclose(fast.numpy(), pooled.numpy(), atol=1e-5)
    assert float(fast[1].abs().max()) == 0.0
    for r in range(6):
        want = oracle.fill_holes(d[r, 0].numpy(), m[r, 0].numpy() > 0)
        np.testing.assert_allclose(fast[r].numpy(), want, atol=1e-5)
    odd = torch.cat([d[:, :, :19, :13] * m[:, :, :19, :13], m[:, :, :19, :13]], 1)    # non-square, odd sides
    np.testing.assert_allclose(fx.fill_holes(odd)[0].numpy(),
                               oracle.fill_holes(odd[0, 0].numpy(), odd[0, 1].numpy() > 0), atol=1e-5)


def test_batched_path_matches_the_oracle_steps():
    """Steps 3-5 of the batched extractor equal the oracles' outlier removal, hole filling,
    normals and colour on the same crops (the production crop of step 2), and the result does
    not depend on chunking/threads."""
    rgb, depth = _scene()
    n = 60
    rects = _random_rects(n, *depth.shape)
    a = fx.raw_rectangle_features(rgb[None], depth[None], rects, np.zeros(n, int), CFG, device="cpu")
    # the production crops (step 2), then each rectangle through the oracles
    atlas, _ = fx.image_channels(rgb[None], depth[None], CFG, None, torch.device("cpu"))
    grid, inside, sx, sy = fx.crop_grid(atlas, torch.as_tensor(rects), torch.zeros(n, dtype=torch.long), 24)
    crops = fx.geometry.sample(atlas, grid).transpose(0, 1).double().numpy()
    inside = inside.numpy() > 0.5
    d_err, n_err = [], []
    for r in range(n):
        d, m = oracle.masked_depth(crops[r, 0], crops[r, 1], inside[r])
        d, m = oracle.remove_depth_outliers(d, m, CFG.outlier_sigma, CFG.outlier_passes)
        z = oracle.fill_holes(d, m)
        nrm = oracle.patch_normals(z, float(sx[r]), float(sy[r]))
        np.testing.assert_array_equal(a.mask[r, 0].numpy() > 0, m)
        np.testing.assert_allclose(a.x[r, 0].numpy(), z * inside[r], atol=1e-6)
        np.testing.assert_allclose(a.x[r, 1:4].numpy(), crops[r, 2:5] * inside[r], atol=1e-5)
        n_err.append(np.abs(a.x[r, 4:].numpy() - nrm * inside[r]))
    n_err = np.stack(n_err)
    assert n_err.max() < 2e-3 and n_err.mean() < 1e-5
    # chunking and worker threads change nothing
    prev = torch.get_num_threads()
    b = fx.raw_rectangle_features(rgb[None], depth[None], rects, np.zeros(n, int), CFG, device="cpu", chunk=7)
    torch.set_num_threads(1)
    try:
        c = fx.raw_rectangle_features(rgb[None], depth[None], rects, np.zeros(n, int), CFG, device="cpu", chunk=n)
    finally:
        torch.set_num_threads(prev)
    assert torch.get_num_threads() == prev                    # the caller's thread setting is kept
    for o in (b, c):
        np.testing.assert_array_equal(o.x.numpy(), a.x.numpy())
        np.testing.assert_array_equal(o.mask.numpy(), a.mask.numpy())


def test_oversampled_features_are_the_area_average_of_the_fine_grid():
    """Step 6 with ``oversample = 2``: the 48x48 steps area-averaged down to 24x24."""
    rgb, depth = _scene()
    rects = _random_rects(20, *depth.shape)
    cfg = dataclasses.replace(CFG, oversample=2)
    a = fx.raw_rectangle_features(rgb, depth, rects, np.zeros(20, int), cfg, device="cpu")
    fine = fx.raw_rectangle_features(rgb, depth, rects, np.zeros(20, int), dataclasses.replace(CFG, size=48),
                                     device="cpu")
    assert a.x.shape == (20, 7, 24, 24)
    m = fine.mask[:, [0, 1]].numpy().reshape(20, 2, 24, 2, 24, 2).mean((3, 5))
    np.testing.assert_allclose(a.mask[:, [0, 1]].numpy(), m, atol=1e-6)
    np.testing.assert_allclose(a.x.numpy(), fine.x.numpy().reshape(20, 7, 24, 2, 24, 2).mean((3, 5)), atol=1e-6)


def _composed_input(rgb, depth, rects, cfg, w=None):
    """Network input by the public steps (raw features, case-wise whitening, training-set
    whitening fitted here unless given, mask scaling) and the whitener."""
    raw = fx.raw_rectangle_features(rgb[None], depth[None], rects, np.zeros(len(rects), int), cfg, device="cpu")
    x, m = raw.flat()
    xw = fx.casewise_depth_whiten(x, m, cfg)
    w = w or fx.FeatureWhitener().fit(xw.numpy(), m.numpy())
    return fx.network_input(w.transform(xw, m), m, cfg), w


def test_steps_7_to_9_equal_the_oracle_and_are_one_function():
    """to_network_input (training and detection) = the public steps 7-9 composed, exactly, and
    the per-rectangle oracle of the definitions; a (depth mask, colour mask) pair gives the
    same numbers as the full 7-channel mask."""
    rgb, depth = _scene()
    rects = _random_rects(30, *depth.shape)
    raw = fx.raw_rectangle_features(rgb[None], depth[None], rects, np.zeros(30, int), CFG, device="cpu")
    x, m = raw.flat()
    xw = fx.casewise_depth_whiten(x, m, CFG)
    w = fx.FeatureWhitener().fit(xw.numpy(), m.numpy())
    got = fx.to_network_input(xw, m, w, CFG)
    np.testing.assert_array_equal(got.numpy(), fx.network_input(w.transform(xw, m), m, CFG).numpy())
    pair = fx.to_network_input(xw, (raw.mask[:, 0], raw.mask[:, 1]), w, CFG)
    np.testing.assert_array_equal(pair.numpy(), got.numpy())
    np.testing.assert_array_equal(fx.to_network_input(xw.numpy(), m.numpy(), w, CFG), got.numpy())   # numpy in
    for r in range(30):
        want = oracle.network_input(x[r].numpy(), m[r].numpy(), w.mean_, w.scale_)
        np.testing.assert_allclose(got[r].numpy(), want, atol=1e-4, rtol=1e-4)


def test_image_rectangle_features_of_the_lenz_preset_equal_its_raw_features():
    """Detection's fused path runs the lenz preset's own steps (chunked as it likes)."""
    from bnsae.config import feature_preset
    cfg = feature_preset("lenz")
    rgb, depth = _scene()
    rects = _random_rects(30, *depth.shape)
    ref, w = _composed_input(rgb, depth, rects, cfg)
    got = fx.image_rectangle_features(rgb, depth, rects, w, cfg, device="cpu", chunk=7)
    np.testing.assert_allclose(got.numpy(), ref.numpy(), atol=1e-4, rtol=1e-5)


def test_image_rectangle_features_equals_composition_of_public_steps():
    rgb, depth = _scene()
    rects = _random_rects(50, *depth.shape)
    ref, w = _composed_input(rgb, depth, rects, CFG)
    for chunk in (13, 1024):
        got = fx.image_rectangle_features(rgb, depth, rects, w, CFG, device="cpu", chunk=chunk)
        np.testing.assert_array_equal(got.numpy(), ref.numpy())      # the training path's steps 7-9
    depth2 = depth.copy()
    depth2[40:60, 50:70] += 0.05                              # same shape, new content: no stale cache
    ref2, _ = _composed_input(rgb, depth2, rects, CFG, w)
    got2 = fx.image_rectangle_features(rgb, depth2, rects, w, CFG, device="cpu")
    np.testing.assert_array_equal(got2.numpy(), ref2.numpy())
    assert fx.image_rectangle_features(rgb, depth, rects[:0], w, CFG, device="cpu").shape == (0, 4032)


def test_image_rectangle_features_into_a_given_buffer():
    """``out=``: the search's reused buffer gets the same values (stale contents overwritten,
    rows past the batch untouched); a buffer of the wrong shape or dtype is refused by name."""
    rgb, depth = _scene()
    rects = _random_rects(30, *depth.shape)
    ref, w = _composed_input(rgb, depth, rects, CFG)
    buf = torch.full((40, 4032), 7.0)
    got = fx.image_rectangle_features(rgb, depth, rects, w, CFG, device="cpu", chunk=11, out=buf[:30])
    assert got.data_ptr() == buf.data_ptr()
    np.testing.assert_array_equal(buf[:30].numpy(), ref.numpy())
    assert torch.all(buf[30:] == 7.0)
    for bad in (torch.empty(29, 4032), torch.empty(30, 4032, dtype=torch.float64), torch.empty(4032, 30).T):
        with pytest.raises(ValueError, match="out must be"):
            fx.image_rectangle_features(rgb, depth, rects, w, CFG, device="cpu", out=bad)


def test_image_symmetric_inputs_equal_the_composition_over_each_view():
    """The rerank's fused inputs: [patch; mirror-cols; mirror-rows; half-turn], each the public
    composition (case-wise whitening, transform_patch, training-set whitening, mask scaling)."""
    rgb, depth = _scene()
    rects = _random_rects(40, *depth.shape)
    _, w = _composed_input(rgb, depth, rects, CFG)
    raw = fx.raw_rectangle_features(rgb[None], depth[None], rects, np.zeros(len(rects), int), CFG, device="cpu")
    x, m = raw.flat()
    xw = fx.casewise_depth_whiten(x, m, CFG)
    views = [(xw, m)] + [fx.transform_patch(xw, m, k, CFG) for k in fx.PATCH_SYMMETRIES]
    ref = torch.cat([fx.network_input(w.transform(v, vm), vm, CFG) for v, vm in views])
    got = fx.image_symmetric_inputs(rgb, depth, rects, w, CFG, device="cpu")
    assert got.shape == (4 * len(rects), 4032)
    np.testing.assert_array_equal(got.numpy(), ref.numpy())
    # the first block is the search's own input; the half turn differs from the patch
    np.testing.assert_array_equal(got[:len(rects)].numpy(),
                                  fx.image_rectangle_features(rgb, depth, rects, w, CFG, device="cpu").numpy())
    assert not np.allclose(got[3 * len(rects):].numpy(), got[:len(rects)].numpy(), atol=1e-3)
    assert fx.image_symmetric_inputs(rgb, depth, rects[:0], w, CFG, device="cpu").shape == (0, 4032)


@pytest.mark.parametrize("flip", ["cols", "rows", "both"])
def test_flip_features_equal_reextraction_in_the_other_vertex_order(flip):
    """Feature-space flips (used to augment positives) == features of the same rectangle
    written in another vertex order, extracted from the image."""
    from bnsae.features import VERTEX_ORDERS, flip_features, raw_rectangle_features
    rng = np.random.default_rng(3)
    H, W = 120, 160
    rgb = rng.integers(0, 255, (H, W, 3)).astype(np.uint8)
    yy, xx = np.mgrid[0:H, 0:W]
    depth = (1.0 + 0.002 * xx + 0.001 * yy + 0.01 * np.sin(xx / 7.0) * np.cos(yy / 5.0)).astype(np.float32)
    from bnsae.data.cornell import rects_from_params
    rects = rects_from_params(np.array([60.0, 90]), np.array([50.0, 70]), np.array([0.3, 2.0]),
                              np.array([40.0, 30]), np.array([20.0, 26])).astype(np.float32)
    a = raw_rectangle_features(rgb, depth, rects, np.zeros(2), device="cpu")
    b = raw_rectangle_features(rgb, depth, rects[:, list(VERTEX_ORDERS[flip])], np.zeros(2), device="cpu")
    ax, am = a.flat()
    bx, bm = b.flat()
    fx, fm = flip_features(ax.numpy(), am.numpy(), flip)
    np.testing.assert_allclose(fx, bx.numpy(), atol=2e-4)
    np.testing.assert_allclose(fm, bm.numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="flip must be"):
        flip_features(ax.numpy(), am.numpy(), "diagonal")


def test_transform_patch_mirrors_and_half_turn():
    """Mirrors reverse the block's columns (rows) and negate Nx (Ny); applied twice they are the
    identity; the half turn is both mirrors and equals the other-corner vertex order's
    ``flip_features``; numpy and torch give the same."""
    import torch
    from bnsae.features import CHANNELS, PATCH_SYMMETRIES, flip_features, transform_patch
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 4032)).astype(np.float32)
    m = rng.uniform(size=(4, 4032)).astype(np.float32)
    blk = x.reshape(4, 7, 24, 24)
    fx, fm = transform_patch(x, m, "mirror-cols")
    f = fx.reshape(4, 7, 24, 24)
    nx = CHANNELS.index("Nx")
    assert f[1, 0, 5, 0] == blk[1, 0, 5, 23] and f[1, nx, 2, 3] == -blk[1, nx, 2, 20]
    assert f[1, CHANNELS.index("Ny"), 2, 3] == blk[1, CHANNELS.index("Ny"), 2, 20]
    np.testing.assert_array_equal(fm.reshape(4, 7, 24, 24)[..., ::-1], m.reshape(4, 7, 24, 24))
    for kind in PATCH_SYMMETRIES:
        twice = transform_patch(*transform_patch(x, m, kind), kind)
        np.testing.assert_array_equal(twice[0], x)
        np.testing.assert_array_equal(twice[1], m)
        tx, tm = transform_patch(torch.as_tensor(x), torch.as_tensor(m), kind)
        np.testing.assert_array_equal(tx.numpy(), transform_patch(x, m, kind)[0])
        np.testing.assert_array_equal(tm.numpy(), transform_patch(x, m, kind)[1])
    both = transform_patch(*transform_patch(x, m, "mirror-cols"), "mirror-rows")
    half = transform_patch(x, m, "half-turn")
    np.testing.assert_array_equal(both[0], half[0])
    np.testing.assert_array_equal(flip_features(x, m, "cols")[0], half[0])
    with pytest.raises(ValueError, match="kind"):
        transform_patch(x, m, "quarter-turn")


def test_image_raw_features_equal_raw_rectangle_features():
    """The one-image path (its per-image work cached for the search) gives the batch path's raw
    features, before and after the cache holds the image, and for a changed image."""
    rgb, depth = _scene()
    rects = _random_rects(20, *depth.shape)
    ref = fx.raw_rectangle_features(rgb[None], depth[None], rects, np.zeros(20, int), CFG, device="cpu")
    for _ in range(2):
        got = fx.image_raw_features(rgb, depth, rects, CFG, device="cpu", chunk=7)
        np.testing.assert_allclose(got.x.numpy(), ref.x.numpy(), atol=1e-5)
        np.testing.assert_array_equal(got.mask.numpy(), ref.mask.numpy())
    depth2 = depth.copy()
    depth2[40:60, 50:70] += 0.05
    ref2 = fx.raw_rectangle_features(rgb[None], depth2[None], rects, np.zeros(20, int), CFG, device="cpu")
    np.testing.assert_allclose(fx.image_raw_features(rgb, depth2, rects, CFG, device="cpu").x.numpy(),
                               ref2.x.numpy(), atol=1e-5)
    assert fx.image_raw_features(rgb, depth, rects[:0], CFG, device="cpu").x.shape == (0, 7, 24, 24)


def test_crop_blocks_are_where_the_keep_aspect_crop_lies_inside_the_rectangle():
    """crop_blocks: the rows and columns of crop_grid's ``inside``; a 90 x 10 px window fills the
    middle 2 of 24 rows and every column, a square every row, a tall one the middle columns."""
    from bnsae.data.cornell import rects_from_params
    rgb, depth = _scene()
    rects = np.concatenate([_random_rects(40, *depth.shape),
                            rects_from_params(np.array([64.0] * 3), np.array([48.0] * 3), np.array([0.3, 1.0, 2.0]),
                                              np.array([90.0, 30.0, 10.0]), np.array([10.0, 30.0, 60.0]))])
    b = fx.crop_blocks(rects, 24)
    atlas, _ = fx.image_channels(rgb, depth, CFG, None, "cpu")
    r = torch.as_tensor(rects, dtype=torch.float32)
    inside = fx.crop_grid(atlas, r, torch.zeros(len(r), dtype=torch.long), 24)[1].numpy() > 0
    for k in range(len(rects)):
        rows, cols = np.nonzero(inside[k].any(1))[0], np.nonzero(inside[k].any(0))[0]
        assert (b[k, 0], b[k, 1], b[k, 2], b[k, 3]) == (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1)
        assert inside[k, b[k, 0]:b[k, 1], b[k, 2]:b[k, 3]].all()       # the block is a full rectangle
    # by hand: 90 x 10 has a 3.75 px step and 40 px padding, row centres (i + .5) 3.75 - 40 in [0, 10]
    # for i = 11, 12; 10 x 60: 2.5 px, 25 px, column centres (j + .5) 2.5 - 25 in [0, 10] for j = 10..13
    assert tuple(b[-3]) == (11, 13, 0, 24) and tuple(b[-2]) == (0, 24, 0, 24) and tuple(b[-1]) == (0, 24, 10, 14)


def test_block_inputs_are_the_network_inputs_columns():
    """image_block_inputs: the block's columns of image_rectangle_features up to float32 rounding
    (the block's statistics are summed over its rows only), for one or several whiteners, and zero
    in the dense input's other columns; a whitener of another threshold too. block_network_input
    of the dense path's own features gives its columns bit for bit (the visible fraction of step 9
    counted over the whole crop), and the whole crop as block is the dense path itself."""
    from bnsae.data.cornell import rects_from_params
    rgb, depth = _scene()
    rng = np.random.default_rng(3)
    wide = rng.uniform(16, 40, 60)                                   # windows twice as wide as high
    rects = rects_from_params(rng.uniform(30, 98, 60), rng.uniform(30, 66, 60), rng.uniform(0, np.pi, 60), wide,
                              wide / 2).astype(np.float32)
    blocks = fx.crop_blocks(rects, 24)
    key = (int(blocks[:, 0].min()), int(blocks[:, 1].max()), int(blocks[:, 2].min()), int(blocks[:, 3].max()))
    assert key != (0, 24, 0, 24)                                     # the test needs padding rows
    ref, w = _composed_input(rgb, depth, rects, CFG)
    w2 = fx.FeatureWhitener(mask_threshold=0.5)
    w2.mean_, w2.scale_ = w.mean_ + 0.1, w.scale_ * 2
    ref2 = fx.image_rectangle_features(rgb, depth, rects, w2, CFG, device="cpu")
    cols = fx.block_columns(key, 24)
    got, got2 = fx.image_block_inputs(rgb, depth, rects, [w, w2], key, CFG, device="cpu", chunk=17)
    np.testing.assert_allclose(got.numpy(), ref.numpy()[:, cols], rtol=0, atol=2e-5)
    np.testing.assert_allclose(got2.numpy(), ref2.numpy()[:, cols], rtol=0, atol=2e-5)
    raw = fx.raw_rectangle_features(rgb[None], depth[None], rects, np.zeros(len(rects), int), CFG, device="cpu")
    xw = fx.casewise_depth_whiten(raw.x, raw.mask.reshape(len(rects), -1), CFG)
    pair = (raw.mask[:, 0], raw.mask[:, 1])
    np.testing.assert_array_equal(fx.block_network_input(xw, pair, w, key, CFG).numpy(), ref.numpy()[:, cols])
    rest = np.setdiff1d(np.arange(4032), cols)
    assert np.all(ref.numpy()[:, rest] == 0) and np.all(ref2.numpy()[:, rest] == 0)
    full = fx.image_block_inputs(rgb, depth, rects, [w], (0, 24, 0, 24), CFG, device="cpu")[0]
    np.testing.assert_array_equal(full.numpy(), ref.numpy())
    with pytest.raises(ValueError, match="outs must be"):
        fx.image_block_inputs(rgb, depth, rects, [w], key, CFG, device="cpu", outs=[torch.empty(60, 4032)])


@pytest.mark.parametrize("aspect", [1.5, 4.0, 9.0])
def test_block_extraction_equals_the_dense_crop_for_every_block(aspect):
    """extract_chunk(block=) on windows grouped by their crop block (1 to 16 rows, blocks at the
    middle of the crop, windows with holes and reaching off the image): each block's raw
    features and masks equal the dense crop's there up to float32 rounding, nothing outside the
    block is written, and the dense crop is zero outside it (the padding); casewise_block_whiten
    of the block is the dense case-wise whitening there."""
    from bnsae.data.cornell import rects_from_params
    from bnsae.features.steps import extract_chunk
    rgb, depth = _scene()
    rng = np.random.default_rng(4)
    n = 80
    wide = rng.uniform(12, 60, n)
    rects = rects_from_params(rng.uniform(10, 118, n), rng.uniform(10, 86, n), rng.uniform(0, np.pi, n), wide,
                              wide / aspect).astype(np.float32)
    atlas, o3d = fx.image_channels(rgb, depth, CFG, None, "cpu")
    blocks = fx.crop_blocks(rects, 24)
    keys = np.unique(blocks, axis=0)
    assert len(keys) >= 1 and all(k[1] - k[0] < 24 for k in keys)
    for key in keys:
        i0, i1, j0, j1 = (int(v) for v in key)
        sel = np.nonzero((blocks == key).all(1))[0]
        r = torch.as_tensor(rects[sel])
        idx = torch.zeros(len(sel), dtype=torch.long)
        dense, blk = torch.empty(len(sel), 7, 24, 24), torch.full((len(sel), 7, 24, 24), np.nan)
        md0, mc0 = extract_chunk(atlas, o3d, r, idx, CFG, dense)
        md1, mc1 = extract_chunk(atlas, o3d, r, idx, CFG, blk, block=(i0, i1, j0, j1))
        b, d = blk.numpy()[:, :, i0:i1, j0:j1], dense.numpy()[:, :, i0:i1, j0:j1]
        np.testing.assert_array_equal(mc1.numpy(), mc0.numpy()[:, i0:i1, j0:j1])
        np.testing.assert_array_equal(md1.numpy(), md0.numpy()[:, i0:i1, j0:j1])
        np.testing.assert_allclose(b[:, 0], d[:, 0], rtol=0, atol=1e-7)    # metres
        np.testing.assert_allclose(b[:, 1:], d[:, 1:], rtol=0, atol=1e-6)
        outside = np.ones((24, 24), bool)
        outside[i0:i1, j0:j1] = False
        assert np.isnan(blk.numpy()[:, :, outside]).all() and not dense.numpy()[:, :, outside].any()
        assert not md0.numpy()[:, outside].any() and not mc0.numpy()[:, outside].any()
        xw = fx.casewise_depth_whiten(dense.reshape(len(sel), -1), (md0, mc0), CFG).reshape(dense.shape)
        got = fx.casewise_block_whiten(torch.as_tensor(d[:, 0].copy()), md1, CFG)
        np.testing.assert_allclose(got.numpy(), xw.numpy()[:, 0, i0:i1, j0:j1], rtol=1e-5, atol=1e-5)
