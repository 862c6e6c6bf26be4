"""Baselines: filters against hand values, shape features, chance, shape and Jiang-style models, FPFH, skips."""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np
import pytest

from bnsae import baselines as bl
from bnsae import config


@pytest.fixture(scope="module")
def cfg():
    return config.BaselineConfig(images_per_batch=2)


# --------------------------------------------------------------------------- a constructed dataset
@dataclass
class Rec:
    image_id: int
    pos: np.ndarray
    neg: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray | None
    points: np.ndarray | None = None
    object_id: int = 0

    @property
    def pcd_path(self):
        return None if self.points is None else f"pcd{self.image_id:04d}.txt"


class FakeDS:
    def __init__(self, records):
        self.records = records

    def load_rgb(self, rec):
        return rec.rgb

    def load_depth(self, rec):
        return rec.depth

    def load_points(self, rec):
        return rec.points

    def rectangles(self):
        import pandas as pd
        rows = [(r.image_id, k, lab, r.object_id, "obj")
                for r in self.records
                for k, lab in enumerate([1] * len(r.pos) + [0] * len(r.neg))]
        return pd.DataFrame(rows, columns=["image_id", "rect_index", "label", "object_id", "object_name"])


def _smooth_noise(rng, shape, sigma=3.0):
    import cv2
    x = rng.random(shape).astype(np.float32)
    return cv2.GaussianBlur(x, (0, 0), sigma)


def _rect(cx, cy, theta, w, h):
    from bnsae.data.cornell import rects_from_params
    return rects_from_params(cx, cy, theta, w, h)[0]


def _textured(rng, size=96):
    tex = np.stack([_smooth_noise(rng, (size, size)) for _ in range(3)], -1)
    rgb = np.clip((tex - tex.min()) / (np.ptp(tex) + 1e-9) * 255, 0, 255).astype(np.uint8)
    depth = (0.8 - 0.03 * _smooth_noise(rng, (size, size), 5.0)).astype(np.float32)
    depth[30:60, 40:56] -= 0.04                    # a box standing on the table
    return rgb, depth


# --------------------------------------------------------------------------- filters
def test_laws_masks_hand_values():
    masks, names = bl.laws_masks()
    assert masks.shape == (9, 3, 3) and len(names) == 9
    m = dict(zip(names, masks))
    np.testing.assert_array_equal(m["L3L3"], [[1, 2, 1], [2, 4, 2], [1, 2, 1]])
    np.testing.assert_array_equal(m["L3E3"], [[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]])
    np.testing.assert_array_equal(m["E3L3"], [[-1, -2, -1], [0, 0, 0], [1, 2, 1]])
    np.testing.assert_array_equal(m["S3S3"], [[1, -2, 1], [-2, 4, -2], [1, -2, 1]])
    np.testing.assert_array_equal(m["E3S3"], [[1, -2, 1], [0, 0, 0], [-1, 2, -1]])
    for n in names:
        if n != "L3L3":
            assert m[n].sum() == 0, n


def test_edge_filters_hand_values():
    k = bl.edge_filters((0, 90, 45), sigma_across=1.0, sigma_along=2.0)
    k0 = k[0]
    # unnormalised K[dy, dx] = dx exp(-dx^2/2 - dy^2/8); ratios are normalisation-free
    assert k0[2, 2] == 0 and np.all(k0[:, 2] == 0)
    assert k0[2, 3] / k0[2, 4] == pytest.approx(np.exp(-0.5) / (2 * np.exp(-2.0)))
    assert k0[1, 3] / k0[2, 3] == pytest.approx(np.exp(-1 / 8))
    assert k0[2, 1] == pytest.approx(-k0[2, 3])
    assert np.abs(k).sum(axis=(1, 2)) == pytest.approx(np.ones(3))
    np.testing.assert_allclose(k[1], k0.T, atol=1e-12)           # 90 deg: y derivative, y down
    np.testing.assert_allclose(k[2], k[2].T, atol=1e-12)          # 45 deg: symmetric about the diagonal
    assert k[2][3, 3] > 0 and k[2][1, 1] < 0


def test_filter_responses_on_ramp_and_constant():
    h, w = 20, 30
    ramp = np.tile(np.linspace(0, 255, w), (h, 1))
    rgb = np.repeat(ramp[..., None], 3, -1).astype(np.uint8)[None]
    r = bl.filter_responses(rgb, device="cpu")[0].numpy()          # (17, H, W)
    _, names, _ = bl.filter_bank()
    idx = {n: i for i, n in enumerate(names)}
    inner = (slice(3, -3), slice(3, -3))
    assert (r[idx["edge0"]][inner] > 0.01).all()
    assert np.abs(r[idx["edge90"]][inner]).max() < 1e-3
    assert (r[idx["L3E3"]][inner] > 0).all()
    assert np.abs(r[idx["E3L3"]][inner]).max() < 1e-4
    flat = np.full((1, h, w, 3), 100, np.uint8)
    rf = bl.filter_responses(flat, device="cpu")[0].numpy()
    for n in names:
        if n == "L3L3":
            np.testing.assert_allclose(rf[idx[n]], 100 / 255, atol=1e-5)
        elif n not in ("Cb", "Cr"):
            assert np.abs(rf[idx[n]]).max() < 1e-5, n
    np.testing.assert_allclose(rf[idx["Cb"]], 0, atol=1e-5)      # grey: no chroma


# --------------------------------------------------------------------------- shape and chance
def test_shape_features_known_rectangle():
    r = np.array([[[10, 10], [40, 10], [40, 30], [10, 30]]], float)
    np.testing.assert_allclose(bl.shape_features(r), [[30, 20, 1.5]])
    rr = _rect(50, 60, 0.7, 36, 12)[None]
    np.testing.assert_allclose(bl.shape_features(rr), [[36, 12, 3.0]])


def test_chance_is_fifty_percent_and_seeded():
    rng = np.random.default_rng(5)
    y = rng.integers(0, 2, 20000)
    X = np.zeros((len(y), 1))
    m = bl.make_baseline("chance", seed=1).fit(X, y)
    acc = m.score(X, y)
    assert abs(acc - 0.5) < 0.02
    np.testing.assert_array_equal(m.predict_proba(X), bl.make_baseline("chance", 1).fit(X, y).predict_proba(X))
    assert not np.array_equal(m.predict(X), bl.make_baseline("chance", 2).fit(X, y).predict(X))


def test_shape_baseline_learns_aspect_ratio():
    rng = np.random.default_rng(0)
    n = 600
    w = rng.uniform(10, 80, n)
    ratio = rng.uniform(0.3, 3.0, n)
    y = (ratio > 1.2).astype(int)
    rects = np.stack([_rect(100, 100, t, a, a / q) for t, a, q in zip(rng.uniform(0, np.pi, n), w, ratio)])
    m = bl.make_baseline("shape", seed=0).fit(rects[:400], y[:400])
    assert m.score(rects[400:], y[400:]) > 0.9
    p = m.predict_proba(bl.shape_features(rects[400:]))           # (N, 3) input works too
    assert p.shape == (200, 2)
    np.testing.assert_allclose(p.sum(1), 1)
    with pytest.raises(ValueError):
        m.predict(np.zeros((3, 5)))


def test_linear_svm_scores_and_clone():
    from sklearn.base import clone
    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 10))
    y = (X[:, 0] + 0.3 * rng.normal(size=300) > 0).astype(int)
    m = bl.linear_svm(seed=0).fit(X, y)
    assert m.score(X, y) > 0.85
    d = m.decision_function(X)
    p = m.predict_proba(X)[:, 1]
    assert np.all(np.diff(p[np.argsort(d)]) >= 0)
    np.testing.assert_array_equal(m.predict(X), (p > 0.5).astype(int))
    assert clone(m).get_params()["svm__C"] == config.BaselineConfig().svm_C


def test_make_baseline_names():
    assert bl.BASELINES == ("chance", "shape", "jiang", "jiang+fpfh")
    for name in bl.BASELINES:
        assert hasattr(bl.make_baseline(name, 0), "predict_proba")
    with pytest.raises(ValueError):
        bl.make_baseline("lenz", 0)


# --------------------------------------------------------------------------- histogram binning
def test_histogram_binning_fits_training_mass():
    lay = bl.jiang_layout()
    rng = np.random.default_rng(0)
    n = 50
    hf = rng.random((n,) + lay["filters_shape"]) ** 8           # skewed fine histograms
    hf /= hf.sum(-1, keepdims=True)
    hd = rng.random((n,) + lay["depth_shape"])
    hd /= hd.sum(-1, keepdims=True)
    X = np.concatenate([hf.reshape(n, -1), hd.reshape(n, -1), rng.normal(size=(n, len(bl.DEPTH_COMPARISONS)))], 1)
    b = bl.HistogramBinning(5, 15).fit(X[:30])
    Z = b.transform(X)
    widths = [len(s) for s in b.filter_starts_]
    assert all(1 <= k <= 5 for k in widths) and len(b.depth_starts_) <= 15
    off = 0
    for c, k in enumerate(widths):                               # each coarse histogram still sums to 1
        blk = Z[:, off:off + 3 * k].reshape(n, 3, k)
        np.testing.assert_allclose(blk.sum(-1), 1, atol=1e-9)
        np.testing.assert_allclose(blk[:, :, 0], hf[:, :, c, :b.filter_starts_[c][1] if k > 1 else None].sum(-1))
        off += 3 * k
    np.testing.assert_allclose(Z[:, -len(bl.DEPTH_COMPARISONS):], X[:, -len(bl.DEPTH_COMPARISONS):])
    # roughly equal training mass per coarse bin for a filter
    pooled = b.transform(X[:30])[:, :3 * widths[0]].reshape(30, 3, widths[0]).sum((0, 1))
    if widths[0] == 5:
        assert pooled.max() / pooled.sum() < 0.5
    # edges depend on training rows only
    b2 = bl.HistogramBinning(5, 15).fit(X[:30])
    X2 = X.copy()
    X2[30:] = X2[30:][::-1]
    assert [list(s) for s in b2.fit(X2[:30]).filter_starts_] == [list(s) for s in b.filter_starts_]


# --------------------------------------------------------------------------- Jiang features
def _two_image_ds(seed=0):
    rng = np.random.default_rng(seed)
    recs = []
    for i in range(2):
        rgb, depth = _textured(rng)
        pos = np.stack([_rect(48, 45, 0.0, 40, 16), _rect(47, 44, 0.3, 36, 14)])
        neg = np.stack([_rect(25, 25, 1.0, 20, 20)])
        recs.append(Rec(100 + i, pos, neg, rgb, depth))
    return FakeDS(recs)


def test_jiang_features_shape_order_finite(cfg):
    ds = _two_image_ds()
    Fm, kept, skipped = bl.jiang_features(ds, progress=False, cfg=cfg, device="cpu")
    lay = bl.jiang_layout()
    assert Fm.shape == (6, lay["width"]) and Fm.dtype == np.float32
    assert np.isfinite(Fm).all() and skipped == 0
    np.testing.assert_array_equal(kept, np.arange(6))
    hf = Fm[:, lay["filters"]].reshape((-1,) + lay["filters_shape"])
    np.testing.assert_allclose(hf.sum(-1), 1, atol=1e-5)
    hd = Fm[:, lay["depth"]].reshape((-1,) + lay["depth_shape"])
    np.testing.assert_allclose(hd.sum(-1), 1, atol=1e-5)
    comp = dict(zip(bl.DEPTH_COMPARISONS, Fm[:, lay["comparisons"]].T))
    # the first positive straddles the box (x 40..55 raised 4 cm): middle nearer than the plates
    assert comp["middle-plates"][0] < -0.02
    # a subset by index gives the same rows as the full run
    F1, kept1, _ = bl.jiang_features(ds, [1], progress=False, cfg=cfg, device="cpu")
    np.testing.assert_array_equal(kept1, [3, 4, 5])
    np.testing.assert_allclose(F1, Fm[3:], atol=1e-6)


def _rotation_map():
    """For each filter k: (m, sign) with response_k(rot90(I)) = sign * rot90(response_m(I))."""
    bank, _, channel = bl.filter_bank()
    r = 2
    out = []
    for k in range(len(bank)):
        kp = np.zeros_like(bank[k])
        for a in range(-r, r + 1):
            for b in range(-r, r + 1):
                kp[a + r, b + r] = bank[k][-b + r, a + r]         # K'[a, b] = K[-b, a]
        hit = [(m, s) for m in range(len(bank)) for s in (1, -1)
               if channel[m] == channel[k] and np.allclose(s * bank[m], kp, atol=1e-9)]
        assert hit, k
        out.append(hit[0])
    return out


def test_jiang_features_invariant_to_rotating_image_and_rectangle(cfg):
    rng = np.random.default_rng(1)
    size = 96
    rgb, depth = _textured(rng, size)
    rects = np.stack([_rect(48, 45, 0.0, 40, 16), _rect(40, 50, 0.5, 30, 18), _rect(60, 40, 2.0, 24, 24)])
    # np.rot90 (counter-clockwise): pixel (x, y) moves to (y, W - 1 - x)
    rot = np.stack([rects[..., 1], size - 1 - rects[..., 0]], -1)
    ds = FakeDS([Rec(1, rects, np.zeros((0, 4, 2)), rgb, depth),
                 Rec(2, rot, np.zeros((0, 4, 2)), np.ascontiguousarray(np.rot90(rgb)),
                     np.ascontiguousarray(np.rot90(depth)))])
    Fm, _, _ = bl.jiang_features(ds, progress=False, cfg=cfg, device="cpu")
    lay = bl.jiang_layout()
    a, b = Fm[:3], Fm[3:]
    hf_a = a[:, lay["filters"]].reshape((-1,) + lay["filters_shape"])
    hf_b = b[:, lay["filters"]].reshape((-1,) + lay["filters_shape"])
    expect = np.empty_like(hf_a)
    for k, (m, s) in enumerate(_rotation_map()):
        expect[:, :, k] = hf_a[:, :, m] if s > 0 else hf_a[:, :, m, ::-1]
    assert sorted(m for m, _ in _rotation_map()) == list(range(17))     # a permutation
    err = np.abs(hf_b - expect).sum(-1).mean()                   # L1 between histograms, in [0, 2]
    other = np.abs(hf_a[[0]] - hf_a[[1, 2]]).sum(-1).mean()     # between different rectangles
    assert err < 0.25 * other, (err, other)
    rest = slice(lay["depth"].start, lay["width"])
    np.testing.assert_allclose(b[:, lay["comparisons"]], a[:, lay["comparisons"]], atol=2e-3)
    assert np.abs(b[:, rest] - a[:, rest]).sum() < 0.25 * np.abs(a[[0], rest] - a[[1], rest]).sum()


def test_jiang_baseline_learns_depth_step(cfg):
    rng = np.random.default_rng(2)
    recs = []
    for i in range(12):
        rgb, depth = _textured(rng, 64)
        depth[:] = 0.8 - 0.005 * _smooth_noise(rng, (64, 64), 4.0)
        depth[20:44, 26:38] -= 0.05                              # object across the middle
        pos = np.stack([_rect(32, 32, t, 30, 12) for t in rng.uniform(-0.2, 0.2, 3)])
        neg = np.stack([_rect(32 + dx, 32, 0.0, 30, 12) for dx in (-9, 9, 10)])   # object under a plate
        recs.append(Rec(i, pos, neg, rgb, depth))
    ds = FakeDS(recs)
    Fm, kept, _ = bl.jiang_features(ds, progress=False, cfg=cfg, device="cpu")
    y = ds.rectangles().label.to_numpy()[kept]
    m = bl.make_baseline("jiang", 0).fit(Fm[:48], y[:48])
    assert m.score(Fm[48:], y[48:]) >= 0.9
    p = m.predict_proba(Fm[48:])
    assert p.shape == (24, 2)
    with pytest.raises(ValueError):
        bl.make_baseline("jiang+fpfh", 0).fit(Fm, y)              # no FPFH columns


# --------------------------------------------------------------------------- FPFH and skips
def _cloud(size=64, f=100.0):
    """A camera-frame cloud: table at 0.8 m with a 4 cm box, a hole of missing points."""
    v, u = np.mgrid[0:size, 0:size].astype(np.float32)
    z = np.full((size, size), 0.8, np.float32)
    z[20:44, 26:38] -= 0.04
    pts = np.stack([(u - size / 2) / f * z, (v - size / 2) / f * z, z], -1)
    pts[50:, 50:] = np.nan
    return pts


def test_fpfh_map_and_features(cfg):
    pts = _cloud()
    fcfg = config.BaselineConfig(images_per_batch=2, fpfh_stride=1, fpfh_normal_radius_m=0.03, fpfh_radius_m=0.05)
    fm, valid = bl.fpfh_map(pts, fcfg)
    assert fm.shape == (33, 64, 64) and valid.sum() == 64 * 64 - 14 * 14
    assert np.all(fm[:, ~valid] == 0) and np.isfinite(fm).all()
    # each of FPFH's three 11-bin sub-histograms carries the same mass at every point
    sub = fm[:, valid].reshape(3, 11, -1).sum(1)
    np.testing.assert_allclose(sub[0], sub[1], rtol=1e-3)
    rgb = np.full((64, 64, 3), 128, np.uint8)
    depth = np.linalg.norm(np.nan_to_num(pts), axis=-1).astype(np.float32)
    flat = _rect(12, 12, 0.0, 12, 12)                     # on the table only
    edge = _rect(32, 32, 0.0, 30, 12)                     # across the box
    flat2 = _rect(52, 12, 0.4, 14, 10)                    # elsewhere on the table
    ds = FakeDS([Rec(0, np.stack([flat, edge, flat2]), np.zeros((0, 4, 2)), rgb, depth, pts)])
    Fm, kept, skipped = bl.jiang_features(ds, with_fpfh=True, progress=False, cfg=fcfg, device="cpu")
    lay = bl.jiang_layout(True)
    assert Fm.shape == (3, lay["width"]) and skipped == 0
    h = Fm[:, lay["fpfh"]]
    # the crop-sampled mean matches the exact mean over the points inside the (axis-aligned) flat rectangle
    exact = fm[:, 6:18, 6:18].reshape(33, -1).mean(1)
    np.testing.assert_allclose(h[0], exact, atol=0.05 * exact.max())
    # open3d's sub-histograms each sum to 200 here; the mean keeps that
    np.testing.assert_allclose(h.reshape(3, 3, 11).sum(-1), sub[0].mean(), rtol=1e-3)
    assert np.abs(h[0] - h[1]).sum() > 5.0                # the box's edges show ...
    assert np.abs(h[0] - h[2]).sum() < 0.2 * np.abs(h[0] - h[1]).sum()   # ... flat table looks alike


def test_skipped_rectangles_are_counted(cfg):
    ds = _two_image_ds()
    ds.records[0].points = _cloud(96)
    with pytest.warns(UserWarning, match="3 of 6 rectangles skipped.*no point cloud: 3"):
        Fm, kept, skipped = bl.jiang_features(ds, with_fpfh=True, progress=False, cfg=cfg, device="cpu")
    assert skipped == 3 and Fm.shape[0] == 3
    np.testing.assert_array_equal(kept, [0, 1, 2])
    ds.records[0].depth = None                                    # no depth at all: plain Jiang skips too
    with pytest.warns(UserWarning, match="no depth: 3"):
        Fm, kept, skipped = bl.jiang_features(ds, progress=False, cfg=cfg, device="cpu")
    assert skipped == 3
    np.testing.assert_array_equal(kept, [3, 4, 5])


def test_fpfh_from_backprojected_depth(cfg):
    ds = _two_image_ds()
    dcfg = config.BaselineConfig(images_per_batch=2, fpfh_source="depth")
    with warnings.catch_warnings():
        warnings.simplefilter("error")                            # nothing skipped, no warning
        Fm, kept, skipped = bl.jiang_features(ds, [0], with_fpfh=True, progress=False, cfg=dcfg, device="cpu")
    assert skipped == 0 and Fm.shape == (3, bl.jiang_layout(True)["width"])
    assert (Fm[:, bl.jiang_layout(True)["fpfh"]].sum(1) > 0).all()


# --------------------------------------------------------------------------- real sample
def test_real_sample_imagewise_folds(real_ds):
    from bnsae.data.splits import kfold_indices
    table = real_ds.rectangles()
    t0 = time.perf_counter()
    Fm, kept, skipped = bl.jiang_features(real_ds, progress=False, device="cpu")
    t_feat = time.perf_counter() - t0
    assert Fm.shape[0] == 470 and skipped == 0 and np.isfinite(Fm).all()
    np.testing.assert_array_equal(kept, np.arange(470))
    y = table.label.to_numpy()
    rects = real_ds.all_rects()
    folds = kfold_indices(table.image_id.to_numpy(), k=5, seed=0)
    acc = {}
    for name, X in (("chance", rects), ("shape", rects), ("jiang", Fm)):
        acc[name] = np.mean([bl.make_baseline(name, 0).fit(X[tr], y[tr]).score(X[te], y[te]) for tr, te in folds])
    print(f"\nreal sample, image-wise 5-fold accuracy: {acc}; jiang features {t_feat:.1f} s")
    assert acc["shape"] > 0.75 and acc["jiang"] > 0.75
    with pytest.warns(UserWarning, match="470 of 470"):
        Ff, kf, sf = bl.jiang_features(real_ds, with_fpfh=True, progress=False, device="cpu")
    assert sf == 470 and Ff.shape == (0, bl.jiang_layout(True)["width"])
