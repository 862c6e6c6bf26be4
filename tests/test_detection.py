"""Lenz's search (docs/method.md s.8): object region, candidate windows, eq. (3) argmax, cascade."""

import cv2
import numpy as np
import pytest

from bnsae.config import SearchConfig, profile
from bnsae.rectangles import rect_params, rects_from_params
from bnsae.detection import (Evaluator, band_width, detect, detect_cascade, generate_candidates, object_mask,
                             score_heatmap, search_region, search_windows, table_surface)
from bnsae.metrics import rectangle_metric

H, W = 480, 640
PAPER = SearchConfig()
LENZ_RULE = SearchConfig(candidate_rule="coverage")


def _scene(rng, bar=((320, 240), (120, 36), 30.0)):
    """Textured background, the same scene with a dark rotated bar on it, and the bar's mask."""
    bg = rng.integers(150, 230, (H, W, 3)).astype(np.uint8)
    rgb = bg.copy()
    box = cv2.boxPoints(bar).astype(np.int32)
    mask = np.zeros((H, W), np.uint8)
    cv2.fillPoly(mask, [box], 1)
    rgb[mask.astype(bool)] = (30, 40, 50)
    return rgb, bg, mask.astype(bool)


def _poly_mask(rect):
    """Pixels whose centre lies inside ``rect`` (independent of the search's resampling)."""
    x0, y0 = np.floor(rect.min(0)).astype(int)
    x1, y1 = np.ceil(rect.max(0)).astype(int) + 1
    ys, xs = np.mgrid[y0:y1, x0:x1]
    p = np.stack([xs.ravel(), ys.ravel()], -1).astype(float)
    e = np.roll(rect, -1, 0) - rect
    cross = lambda a, b: a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    s = np.sign(cross(e[0], e[1]))
    inside = np.all([(cross(e[k], p - rect[k]) * s) >= 0 for k in range(4)], axis=0)
    return xs.ravel()[inside], ys.ravel()[inside]


# --------------------------------------------------------------------------- object region
def test_object_mask_from_background_picks_largest_blob_ignores_border():
    rng = np.random.default_rng(0)
    rgb, bg, bar = _scene(rng)
    rgb[200:215, 150:160] = 0             # a small second blob: not the object
    rgb[0:90, 0:300] = 0                  # a huge blob inside the 100 px border: ignored
    mask, region = object_mask(rgb, background=bg, cfg=PAPER)
    assert (mask == bar).all()
    ys, xs = np.nonzero(bar)
    assert region == (xs.min() - 20, ys.min() - 20, xs.max() + 21, ys.max() + 21)
    empty, reg0 = object_mask(bg, background=bg, cfg=PAPER)
    assert not empty.any() and reg0 == (100, 100, 540, 380)


def test_object_mask_from_depth_above_table():
    yy, xx = np.mgrid[0:H, 0:W]
    table = (0.8 + 0.0012 * yy + 1e-6 * (xx - 320) ** 2).astype(np.float32)   # tilted, curved (range-like)
    depth = table.copy()
    box = np.zeros((H, W), bool)
    box[220:270, 300:380] = True
    depth[box] -= 0.03                    # a 3 cm high object
    depth[100:120, 100:540] -= 0.2        # something cut by the border (the backboard): passed over
    mask, region = object_mask(np.zeros((H, W, 3), np.uint8), depth=depth, cfg=PAPER)
    assert (mask == box).all()
    assert region == (280, 200, 400, 290)
    # a surface the caller fitted already gives the same mask; one of another shape is refused
    fitted = table_surface(depth, border=int(PAPER.border))
    again, region2 = object_mask(np.zeros((H, W, 3), np.uint8), depth=depth, cfg=PAPER, surface=fitted)
    assert (again == box).all() and region2 == region
    lowered, _ = object_mask(np.zeros((H, W, 3), np.uint8), depth=depth, cfg=PAPER, surface=fitted - 0.05)
    assert not (lowered & box).any()                      # read against the surface given: 3 cm < 5 cm
    with pytest.raises(ValueError, match="surface of shape"):
        object_mask(np.zeros((H, W, 3), np.uint8), depth=depth, cfg=PAPER, surface=fitted[:-1])


def test_search_region_is_the_padded_clipped_box_of_the_mask():
    mask = np.zeros((H, W), bool)
    mask[200:260, 300:400] = True
    assert search_region(mask, 20) == (280, 180, 420, 280)
    mask[:] = False
    mask[5:30, 620:640] = True                                    # clipped at the image's edge
    assert search_region(mask, 20) == (600, 0, 640, 50)
    assert search_region(np.zeros((H, W), bool), 20) == (0, 0, W, H)
    assert search_region(np.zeros((H, W), bool), 20, default=(100, 100, 540, 380)) == (100, 100, 540, 380)
    # the region object_mask returns is this one, and search_windows defaults to it
    rgb, bg, bar = _scene(np.random.default_rng(1))
    m, region = object_mask(rgb, background=bg, cfg=PAPER)
    assert region == search_region(m, PAPER.pad)
    a, b = search_windows(m, None, LENZ_RULE, region), search_windows(m, None, LENZ_RULE)
    assert a.region == b.region and np.array_equal(a.rects, b.rects)


# --------------------------------------------------------------------------- candidates
@pytest.mark.parametrize("cfg", [PAPER, LENZ_RULE], ids=["band", "coverage"])
def test_candidates_legal_sizes_angles_stride_and_coverage(cfg):
    rng = np.random.default_rng(1)
    _, _, bar = _scene(rng, ((300, 250), (90, 30), 20.0))
    mask, region = object_mask(*_scene(rng, ((300, 250), (90, 30), 20.0))[:2], cfg=cfg)
    assert (mask == bar).all()
    cand = search_windows(mask, None, cfg, region)
    rects = cand.rects
    assert len(rects) > 100
    cx, cy, th, w, h = rect_params(rects)
    assert set(np.round(w).astype(int)) <= set(PAPER.widths)
    assert set(np.round(h).astype(int)) <= set(PAPER.heights)
    assert (w >= h - 1e-9).all()
    deg = np.rad2deg(th) % 15
    assert np.allclose(np.minimum(deg, 15 - deg), 0, atol=1e-6)          # on the 15 degree grid
    assert set(np.round(cand.angle_deg).astype(int)) <= set(PAPER.angles_deg)
    # centres on the stride grid of the frame rotated about the region centre
    ox, oy = cand.centre
    s = (cx - ox) * np.cos(th) + (cy - oy) * np.sin(th)
    t = -(cx - ox) * np.sin(th) + (cy - oy) * np.cos(th)
    assert np.allclose(s / 10, np.round(s / 10), atol=1e-6)
    assert np.allclose(t / 10, np.round(t / 10), atol=1e-6)
    # every window (coverage rule) or its middle band (band rule) on the mask as required
    # (independent rasterisation, resampling slack)
    if cfg.candidate_rule == "coverage":
        probe, need = rects[::7], cfg.min_object_fraction
    else:
        bw = np.array([band_width(int(round(v)), cfg.band_fraction) for v in w[::7]])
        probe, need = rects_from_params(cx[::7], cy[::7], th[::7], bw, h[::7]), cfg.min_band_fraction
    cov = np.array([mask[y, x].mean() for x, y in map(_poly_mask, probe)])
    assert cov.min() >= need - 0.05
    # corners inside the region
    x0, y0, x1, y1 = region
    assert (rects[..., 0] >= x0 - 0.5).all() and (rects[..., 0] <= x1 - 0.5).all()
    assert (rects[..., 1] >= y0 - 0.5).all() and (rects[..., 1] <= y1 - 0.5).all()
    # the windows cover the object
    covered = np.zeros_like(mask)
    for r in rects:
        x, y = _poly_mask(r)
        ok = (x >= 0) & (x < W) & (y >= 0) & (y < H)
        covered[y[ok], x[ok]] = True
    assert covered[mask].mean() > 0.99


@pytest.mark.parametrize("rule", ["coverage", "band"])
def test_candidates_equal_brute_force_enumeration(rule):
    """Vectorised coverage == window-by-window polygon coverage (away from the threshold):
    of the whole window (Lenz's rule) or of its middle band (the band rule)."""
    cfg = SearchConfig(angles_deg=(0, 45, 120), heights=(10, 30), widths=(10, 30, 50), stride=10,
                       candidate_rule=rule, min_object_fraction=0.5, min_band_fraction=0.5, band_fraction=0.5)
    rng = np.random.default_rng(2)
    _, _, mask = _scene(rng, ((320, 240), (70, 26), 10.0))
    region = (260, 190, 381, 291)
    got = search_windows(mask, None, cfg, region)
    ox, oy = got.centre
    R = int(np.ceil(np.hypot(121, 101) / 2 / 10)) * 10
    ks = np.arange(-R, R + 1, 10)
    key = lambda a, s, t, w, h: (int(a), int(round(s)), int(round(t)), int(w), int(h))
    have = {key(*v) for v in zip(got.angle_deg, *got.centre_st.T, got.width, got.height)}
    must, must_not = 0, 0
    for a in cfg.angles_deg:
        th = np.deg2rad(a)
        for h in cfg.heights:
            for w in cfg.widths:
                if w < h:
                    continue
                for s in ks:
                    for t in ks:
                        c = (ox + s * np.cos(th) - t * np.sin(th), oy + s * np.sin(th) + t * np.cos(th))
                        r = rects_from_params(c[0], c[1], th, w, h)[0]
                        if not ((r[:, 0] >= region[0] - .5).all() and (r[:, 0] <= region[2] - .5).all()
                                and (r[:, 1] >= region[1] - .5).all() and (r[:, 1] <= region[3] - .5).all()):
                            assert key(a, s, t, w, h) not in have
                            continue
                        probe = r if rule == "coverage" else \
                            rects_from_params(c[0], c[1], th, band_width(w, cfg.band_fraction), h)[0]
                        x, y = _poly_mask(probe)
                        cov = mask[y, x].mean()
                        if cov > 0.6:
                            must += 1
                            assert key(a, s, t, w, h) in have
                        elif cov < 0.4:
                            must_not += 1
                            assert key(a, s, t, w, h) not in have
    assert must > 50 and must_not > 50


def test_candidates_need_valid_corners():
    rng = np.random.default_rng(3)
    _, _, mask = _scene(rng)
    valid = np.ones((H, W), bool)
    valid[:, 320:] = False
    rects = generate_candidates(mask, valid, PAPER)
    allr = generate_candidates(mask, None, PAPER)
    assert 0 < len(rects) < len(allr)
    xi = np.rint(rects[..., 0]).astype(int)
    assert (xi < 320).all()


# --------------------------------------------------------------------------- detection
def _red_scene():
    """A dark bar whose only graspable place is a red band across it."""
    rng = np.random.default_rng(4)
    rgb, bg, mask = _scene(rng, ((320, 240), (140, 30), 0.0))
    grasp = rects_from_params(350, 240, np.deg2rad(90), 50, 20)     # across the bar at x = 350
    x, y = _poly_mask(grasp[0])
    rgb[y, x] = (220, 20, 20)
    return rgb, bg, grasp


def _red_scorer(rgb, depth, rects):
    """Stand-in evaluator: share of red pixels sampled on a 7x7 grid in each rectangle,
    favouring rectangles that fill the band (area up to the band's)."""
    red = ((rgb[..., 0] > 150) & (rgb[..., 1] < 80)).astype(float)
    u = (np.arange(7) + 0.5) / 7
    p1, p2, p4 = rects[:, 0], rects[:, 1], rects[:, 3]
    pts = (p1[:, None, None] + u[None, :, None, None] * (p2 - p1)[:, None, None]
           + u[None, None, :, None] * (p4 - p1)[:, None, None])
    xi = np.clip(np.rint(pts[..., 0]).astype(int), 0, W - 1)
    yi = np.clip(np.rint(pts[..., 1]).astype(int), 0, H - 1)
    frac = red[yi, xi].mean((1, 2))
    area = np.linalg.norm(p2 - p1, axis=1) * np.linalg.norm(p4 - p1, axis=1)
    return frac * np.minimum(area / 1000.0, 1.0)


def test_detect_finds_the_only_graspable_place():
    rgb, bg, grasp = _red_scene()
    smoothed = detect(rgb, None, _red_scorer, PAPER, background=bg)
    assert rectangle_metric(smoothed.top, grasp).correct
    assert (np.diff(smoothed.ranked_on) <= 1e-12).all()
    det = detect(rgb, None, _red_scorer, SearchConfig(smooth="none"), background=bg)
    assert det.n_candidates == len(det.rects) > 100
    assert (np.diff(det.scores) <= 0).all()
    assert np.array_equal(det.top, det.rects[0])
    ok, iou = rectangle_metric(det.top, grasp)
    assert ok and iou > 0.5
    # eq. (3): the top is the argmax of the scorer over the candidates
    assert _red_scorer(rgb, None, det.top[None])[0] == pytest.approx(det.scores.max())


def test_cascade_equals_full_search_when_keeping_everything():
    rgb, bg, grasp = _red_scene()
    rng = np.random.default_rng(5)
    noisy = lambda img, d, r: _red_scorer(img, d, r) + rng.normal(0, 0.3, len(r))
    full = detect(rgb, None, _red_scorer, SearchConfig(smooth="none"), background=bg)
    cas = detect_cascade(rgb, None, noisy, _red_scorer, PAPER, keep=full.n_candidates, background=bg)
    assert np.array_equal(cas.top, full.top)
    assert np.array_equal(cas.rects, full.rects) and np.array_equal(cas.scores, full.scores)
    # keeping only the small scorer's best: the top is then the small scorer's choice
    one = detect_cascade(rgb, None, lambda i, d, r: -rect_params(r)[0], _red_scorer, PAPER, keep=1,
                         background=bg)
    assert len(one.rects) == 1 and one.n_candidates == full.n_candidates
    assert rect_params(one.top[None])[0][0] == pytest.approx(rect_params(full.rects)[0].min())


def test_no_object_gives_no_detection():
    rgb = np.full((H, W, 3), 200, np.uint8)
    det = detect(rgb, None, _red_scorer, PAPER, background=rgb)
    assert det.top is None and len(det.rects) == 0


def test_heatmap_is_max_over_candidates_per_centre():
    r = rects_from_params([100, 100, 200], [50, 50, 60], [0, 1.0, 0], [20, 30, 20], [10, 10, 10])
    heat = score_heatmap(r, np.array([0.2, 0.7, 0.4]), (120, 300))
    assert heat[50, 100] == pytest.approx(0.7) and heat[60, 200] == pytest.approx(0.4)
    assert np.isnan(heat).sum() == 120 * 300 - 2
    assert score_heatmap(r, np.array([0.2, 0.7, 0.4]), (120, 300), spread=2)[52, 98] == pytest.approx(0.7)


# --------------------------------------------------------------------------- with the real network
def test_evaluator_scores_are_the_networks_probabilities():
    import torch
    from bnsae.features import FeatureWhitener, image_rectangle_features
    from bnsae.models import build_model
    rng = np.random.default_rng(6)
    rgb, bg, mask = _scene(rng)
    depth = np.full((H, W), 1.0, np.float32) - 0.03 * mask
    w = FeatureWhitener()
    w.mean_, w.scale_ = np.zeros(4032, np.float32), np.ones(7, np.float32)
    model = build_model("sae+bnsae", hidden=(16, 8), generator=torch.Generator().manual_seed(0)).eval()
    ev = Evaluator(w, model, batch=37, device="cpu")
    rects = generate_candidates(mask, depth > 0, profile("ci").search)[:100]
    s = ev.score(rgb, depth, rects)
    ref = model.predict_proba(image_rectangle_features(rgb, depth, rects, w, device="cpu")).numpy()
    assert s.shape == (len(rects),) and np.allclose(s, ref, atol=1e-5)
    det = detect(rgb, depth, ev, profile("ci").search, background=bg)
    assert det.scores[0] == pytest.approx(ev.score(rgb, depth, det.top[None])[0], abs=1e-5)


# --------------------------------------------------------------------------- experiment layer
def test_detection_accuracy_cross_validation_on_synthetic(synth_root):
    from bnsae.data.cornell import load_dataset
    from bnsae.experiments.detection import detection_accuracy, per_object_iou
    ds = load_dataset(synth_root)
    per_image, summary = detection_accuracy(ds, "sae+bnsae", folds=2, split="object", seed=0, images_per_fold=None)
    assert len(per_image) == summary["images"] == sum(1 for r in ds.records if len(r.pos) and r.has_depth)
    assert set(per_image["fold"]) == {0, 1}
    # object-wise: an object's images all lie in one fold
    assert (per_image.groupby("object_id")["fold"].nunique() == 1).all()
    acc = per_image.groupby("fold")["correct"].mean()
    assert summary["accuracy_mean"] == pytest.approx(acc.mean())
    assert (per_image.loc[per_image["correct"], "best_iou"] > 0.25).all()
    for _, row in per_image[per_image["top"].notna()].iterrows():   # the recorded top re-scores as recorded
        rec = ds.record(row["image_id"])
        assert rectangle_metric(np.array(row["top"]), rec.pos).correct == row["correct"]
    table = per_object_iou(per_image, table=None)
    assert list(table.columns) == ["cornell_objects", "images", "sae+bnsae IoU %"]
    name = per_image["object_name"].iloc[0]
    assert table.loc[name, "sae+bnsae IoU %"] == pytest.approx(
        100 * per_image.loc[per_image["object_name"] == name, "best_iou"].mean())
    t2 = per_object_iou({"sae+bnsae": per_image}, table="II")
    assert t2.loc["Shoe", "paper sae+bnsae %"] == 50.52 and t2.loc["Bulb", "paper sae-reg %"] == 51.78


def test_detection_images_per_fold_cap(synth_root):
    from bnsae.data.cornell import load_dataset
    from bnsae.experiments.detection import detection_accuracy, fold_evaluator
    ds = load_dataset(synth_root)
    per_image, summary = detection_accuracy(ds, "sae+bnsae", folds=2, split="object", seed=0, images_per_fold=1)
    assert len(per_image) == 2 and sorted(per_image["fold"]) == [0, 1] and summary["images_per_fold_cap"] == 1
    again, _ = detection_accuracy(ds, "sae+bnsae", folds=2, split="object", seed=0, images_per_fold=1)
    assert again["image_id"].tolist() == per_image["image_id"].tolist()      # seeded choice
    ev, held_out = fold_evaluator(ds, "sae+bnsae", fold=0, folds=2, split="object")
    assert set(per_image.loc[per_image.fold == 0, "image_id"]) <= set(held_out.tolist())


# --------------------------------------------------------------------------- issue 8: ranking and thin objects
def test_thin_object_reached_by_the_band_rule_not_by_lenz_coverage():
    """A grasp straddles a thin object (a toothbrush): most of its window is table.
    Lenz's 50%-coverage rule keeps no window that passes the rectangle metric;
    the middle-band rule does."""
    rng = np.random.default_rng(11)
    rgb, bg, bar = _scene(rng, ((320, 240), (160, 6), 0.0))           # 160 x 6 px horizontal bar
    grasp = rects_from_params(320, 240, np.deg2rad(90), 60, 20)       # closing across the bar, 60 px opening
    mask, region = object_mask(rgb, bg, cfg=PAPER)
    passing = {}
    for name, cfg in (("band", PAPER), ("coverage", LENZ_RULE)):
        cand = search_windows(mask, None, cfg, region)
        passing[name] = int(rectangle_metric(cand.rects, grasp).correct.sum()) if len(cand.rects) else 0
    assert passing["coverage"] == 0
    assert passing["band"] > 0


def test_saturated_probabilities_are_ranked_by_margin_not_candidate_order():
    """Hundreds of candidates whose float32 P(graspable) is exactly 1.0: the top must be the
    one with the largest logit margin, not the first candidate."""
    import torch

    class Saturated:
        def __init__(self, margins):
            self.m = margins

        def margin(self, rgb, depth, rects):
            return self.m[: len(rects)]

        def score(self, rgb, depth, rects):                  # what a float32 softmax gives
            return torch.sigmoid(torch.as_tensor(self.margin(rgb, depth, rects), dtype=torch.float32)).numpy()

    rgb, bg, grasp = _red_scene()
    cands = generate_candidates(object_mask(rgb, bg, cfg=PAPER)[0], None, PAPER)
    K = len(cands)
    margins = np.full(K, 30.0)                                       # all saturate ...
    best = K // 2
    margins[best] = 40.0                                             # ... one is more confident
    ev = Saturated(margins)
    assert (ev.score(rgb, None, cands) == 1.0).all()                  # probabilities cannot tell them apart
    det = detect(rgb, None, ev, PAPER, background=bg, rects=cands)
    assert np.array_equal(det.top, cands[best])
    assert det.margins[0] == 40.0 and (np.diff(det.margins) <= 0).all()
    # exact ties: the window nearest the object's centroid wins, not the first candidate
    tie = detect(rgb, None, Saturated(np.full(K, 30.0)), PAPER, background=bg, rects=cands)
    mask = object_mask(rgb, bg, cfg=PAPER)[0]
    ys, xs = np.nonzero(mask)
    d = np.hypot(cands.mean(1)[:, 0] - xs.mean(), cands.mean(1)[:, 1] - ys.mean())
    assert np.hypot(*(tie.top.mean(0) - [xs.mean(), ys.mean()])) == pytest.approx(d.min())
    assert not np.array_equal(tie.top, cands[0]) or d.argmin() == 0


def test_margin_is_the_log_odds_of_the_probability():
    import torch
    from bnsae.models import build_model
    model = build_model("sae+bnsae", hidden=(16, 8), generator=torch.Generator().manual_seed(0)).eval()
    x = torch.randn(50, 4032, generator=torch.Generator().manual_seed(1))
    m = model.decision_function(x)
    assert m.dtype == torch.float64 and m.shape == (50,)
    assert torch.allclose(torch.sigmoid(m).float(), model.predict_proba(x), atol=1e-6)
    z = model(x).double()
    assert torch.allclose(m, z[:, 1] - z[:, 0])


def test_position_smoothing_averages_existing_stride_neighbours():
    from bnsae.detection import Candidates, smooth_over_positions
    # one angle/size group on a 3x3 grid with the centre missing, plus a lone window of another size
    st = np.array([[-10, -10], [0, -10], [10, -10], [-10, 0], [10, 0], [-10, 10], [0, 10], [10, 10], [0, 0]], float)
    w = np.array([20.0] * 8 + [40.0])
    vals = np.arange(9, dtype=float)
    cand = Candidates(np.zeros((9, 4, 2)), np.zeros(9), w, np.full(9, 10.0), np.ones(9), st, (0, 0, 1, 1), (0, 0))
    out = smooth_over_positions(cand, vals, 10)
    # corner (-10,-10): itself (0), (0,-10) (1), (-10,0) (3) -> mean 4/3
    assert out[0] == pytest.approx((0 + 1 + 3) / 3)
    # edge (0,-10): 0, 1, 2, 3, 4 (the centre is missing)
    assert out[1] == pytest.approx((0 + 1 + 2 + 3 + 4) / 5)
    assert out[8] == pytest.approx(8.0)                              # alone in its group
    plates = smooth_over_positions(cand, vals, 10, along="plates")   # neighbours along t (p2->p3) only
    assert plates[0] == pytest.approx((0 + 3) / 2) and plates[1] == pytest.approx(1.0)   # (0, 0) is missing
    # on the search: ranking on the smoothed margins changes nothing when all margins are equal
    rgb, bg, grasp = _red_scene()
    det = detect(rgb, None, _red_scorer, PAPER, background=bg)
    raw = detect(rgb, None, _red_scorer, SearchConfig(smooth="none"), background=bg)
    assert det.n_candidates == raw.n_candidates
    assert (np.diff(det.ranked_on) <= 1e-12).all() and np.array_equal(raw.ranked_on, raw.margins)
    with pytest.raises(ValueError, match="smooth"):
        detect(rgb, None, _red_scorer, SearchConfig(smooth="gauss"), background=bg)


def test_rerank_ranks_the_top_windows_by_their_symmetric_margin():
    """A scorer whose margin is the x of the rectangle's first vertex and whose symmetric
    margin is the x of its centre: the reranked top is the rightmost window centre among the
    ``rerank_top`` best, while without reranking it is the rightmost first vertex."""
    class FirstVertexX:
        calls = 0

        def margin(self, rgb, depth, rects):
            return np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2)[:, 0, 0].copy()

        def symmetric_margin(self, rgb, depth, rects):
            FirstVertexX.calls += 1
            return np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2).mean(1)[:, 0]

    rgb, bg, _ = _red_scene()
    cands = generate_candidates(object_mask(rgb, bg, cfg=PAPER)[0], None, PAPER)
    K = len(cands)
    plain = detect(rgb, None, FirstVertexX(), SearchConfig(smooth="none", rerank_top=0), background=bg, rects=cands)
    assert plain.top[0, 0] == pytest.approx(cands[:, 0, 0].max()) and FirstVertexX.calls == 0
    full = detect(rgb, None, FirstVertexX(), SearchConfig(smooth="none", rerank_top=K), background=bg, rects=cands)
    assert FirstVertexX.calls == 1
    centre_x = cands.mean(1)[:, 0]
    assert full.top.mean(0)[0] == pytest.approx(centre_x.max())
    assert full.ranked_on[0] == pytest.approx(centre_x.max())         # what was ranked on: the mean
    assert not np.allclose(plain.top, full.top)
    # only the best 5 by the first vertex's x are reranked: the top is the one of them whose centre is rightmost
    five = detect(rgb, None, FirstVertexX(), SearchConfig(smooth="none", rerank_top=5), background=bg, rects=cands)
    best5 = plain.rects[:5]                                          # (ties in x ordered as the search orders them)
    assert five.top.mean(0)[0] == pytest.approx(best5.mean(1)[:, 0].max())
    assert set(map(bytes, five.rects[:5].round(6))) == set(map(bytes, best5.round(6)))
    np.testing.assert_allclose(five.rects[5:], plain.rects[5:])      # the rest keep their order


def test_symmetric_margin_is_the_same_for_every_vertex_order_and_the_mirrored_scene():
    """The mean margin over a patch and its symmetries (two mirrors, the half turn) depends on
    the grasp only: every listing of the rectangle and the left-right mirror image of the
    scene give the same value, while the plain margin of the patch differs from it."""
    import torch
    from bnsae.features import VERTEX_ORDERS, FeatureWhitener, casewise_depth_whiten, raw_rectangle_features
    from bnsae.models import build_model

    cfg = profile("paper").features
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:H, 0:W]
    rgb = np.stack([(xx * 3 + yy) % 256, (xx * yy // 50) % 256, (yy * 2) % 256], -1).astype(np.uint8)
    depth = (0.7 + 0.02 * np.sin(xx / 17.0) + 0.01 * np.cos(yy / 11.0)
             + 0.03 * ((xx - 300) ** 2 + (yy - 250) ** 2 < 60 ** 2)).astype(np.float32)
    rects = rects_from_params(rng.uniform(250, 350, 6), rng.uniform(200, 300, 6), rng.uniform(0, np.pi, 6),
                              rng.uniform(30, 70, 6), rng.uniform(15, 30, 6))
    raw = raw_rectangle_features(rgb, depth, rects, np.zeros(6, int), cfg, device="cpu")
    x = casewise_depth_whiten(raw.x.reshape(6, -1), raw.mask.reshape(6, -1), cfg).numpy()
    w = FeatureWhitener(mask_threshold=cfg.mask_threshold).fit(x + rng.normal(0, 0.1, x.shape),
                                                               raw.mask.reshape(6, -1).numpy())
    model = build_model("sae+bnsae", hidden=(16, 8), generator=torch.Generator().manual_seed(0)).eval()
    ev = Evaluator(w, model, cfg, device="cpu")
    sym = ev.symmetric_margin(rgb, depth, rects)
    plain = ev.margin(rgb, depth, rects)
    spread = np.ptp(plain)
    assert spread > 0 and np.abs(sym - plain).max() > 0.1 * spread    # not the patch's own margin
    for order in VERTEX_ORDERS.values():
        np.testing.assert_allclose(ev.symmetric_margin(rgb, depth, rects[:, list(order)]), sym,
                                   atol=1e-3 * spread)
    mirrored = rects.copy()
    mirrored[..., 0] = W - 1 - mirrored[..., 0]
    np.testing.assert_allclose(ev.symmetric_margin(np.ascontiguousarray(rgb[:, ::-1]),
                                                   np.ascontiguousarray(depth[:, ::-1]), mirrored),
                               sym, atol=1e-3 * spread)


def test_detect_many_equals_one_search_per_evaluator():
    """:func:`detect_many` with two networks sharing feature settings gives, bit for bit, the
    detections of two separate :func:`detect` calls (one feature extraction for both); an
    evaluator of other feature settings falls back to its own search."""
    import dataclasses

    import torch
    from bnsae.detection import detect_many, shared_margins
    from bnsae.features import FeatureWhitener
    from bnsae.models import build_model
    rng = np.random.default_rng(6)
    rgb, bg, mask = _scene(rng)
    depth = (np.full((H, W), 1.0) - 0.03 * mask + rng.normal(0, 0.002, (H, W))).astype(np.float32)
    cfg = profile("ci").search
    w = FeatureWhitener()
    w.mean_, w.scale_ = rng.normal(0, 0.1, 4032).astype(np.float32), np.full(7, 1.5, np.float32)
    evs = [Evaluator(w, build_model("sae+bnsae", hidden=(16, 8), generator=torch.Generator().manual_seed(s)).eval(),
                     batch=97, device="cpu") for s in (0, 1)]
    rects = generate_candidates(mask, depth > 0, cfg)
    for m, e in zip(shared_margins(evs, rgb, depth, rects), evs):
        np.testing.assert_array_equal(m, e.margin(rgb, depth, rects))
    many = detect_many(rgb, depth, evs, cfg, background=bg)
    for d, e in zip(many, evs):
        one = detect(rgb, depth, e, cfg, background=bg)
        np.testing.assert_array_equal(d.rects, one.rects)
        np.testing.assert_array_equal(d.ranked_on, one.ranked_on)
    assert not np.array_equal(many[0].ranked_on, many[1].ranked_on)       # two networks, two rankings
    other = Evaluator(w, evs[1].model, dataclasses.replace(profile("ci").features, oversample=2), batch=97,
                      device="cpu")
    mixed = detect_many(rgb, depth, [evs[0], other], cfg, background=bg)
    np.testing.assert_array_equal(mixed[1].ranked_on, detect(rgb, depth, other, cfg, background=bg).ranked_on)
    assert detect_many(rgb, depth, [], cfg) == []


def test_the_per_image_feature_cache_sees_an_edit_in_place():
    """The search extracts one image's windows batch by batch from one per-image atlas; an image
    edited in place between two calls (same array objects) gets its own features, the same
    ones a fresh copy of it gets."""
    from bnsae.features import FeatureWhitener, image_rectangle_features
    rng = np.random.default_rng(2)
    rgb, _, mask = _scene(rng)
    depth = (np.full((H, W), 1.0) - 0.03 * mask).astype(np.float32)
    w = FeatureWhitener()
    w.mean_, w.scale_ = np.zeros(4032, np.float32), np.ones(7, np.float32)
    rects = generate_candidates(mask, depth > 0, profile("ci").search)[:40]
    before = image_rectangle_features(rgb, depth, rects, w, device="cpu").clone()
    depth[mask] -= 0.02                                           # in place: same object, new content
    rgb[..., 0] //= 2
    after = image_rectangle_features(rgb, depth, rects, w, device="cpu")
    fresh = image_rectangle_features(rgb.copy(), depth.copy(), rects, w, device="cpu")
    assert not np.array_equal(before.numpy(), after.numpy())
    np.testing.assert_array_equal(after.numpy(), fresh.numpy())


def test_table_surface_recovers_a_polynomial_table_under_an_object():
    """A table that is exactly a degree-3 polynomial of the pixel coordinates, with a box
    standing 5 cm above it and a patch of missing depth: the robust fit returns the table
    everywhere, under the box and the hole included (to float32 rounding)."""
    from bnsae.detection import table_surface
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    u, v = (xx - W / 2) / W, (yy - H / 2) / H
    table = 0.9 + 0.08 * v - 0.03 * u + 0.02 * u * v + 0.05 * v ** 2 - 0.01 * u ** 3
    depth = table.copy()
    depth[200:280, 260:380] -= 0.05                                     # the object
    depth[40:60, 500:560] = 0.0                                         # no data
    got = table_surface(depth.astype(np.float32), border=10)
    assert got.dtype == np.float32 and got.shape == (H, W)
    np.testing.assert_allclose(got, table, atol=2e-6)


def test_window_margins_equal_the_dense_network_on_every_window():
    """The search's margins from the crop blocks' columns (window_margins) equal the network on
    the dense input (image_rectangle_features + decision_function) up to float32 rounding, for
    windows of every shape (wide, square, tall, random) and batch splits; a model whose first
    layer is not sigm(W x + b) (bnsae+bnsae) gets the dense input and the same margins."""
    import torch
    from bnsae.detection import window_blocks, window_margins
    from bnsae.features import FeatureWhitener, image_rectangle_features
    from bnsae.models import build_model
    rng = np.random.default_rng(6)
    rgb, bg, mask = _scene(rng)
    depth = (np.full((H, W), 1.0) - 0.03 * mask + rng.normal(0, 0.002, (H, W))).astype(np.float32)
    depth[rng.random((H, W)) < 0.03] = 0.0
    w = FeatureWhitener()
    w.mean_, w.scale_ = rng.normal(0, 0.1, 4032).astype(np.float32), np.full(7, 1.5, np.float32)
    n = 200
    rects = rects_from_params(rng.uniform(250, 390, n), rng.uniform(180, 300, n), rng.uniform(0, np.pi, n),
                              rng.choice([10.0, 30.0, 50.0, 90.0], n), rng.choice([10.0, 30.0, 50.0, 90.0], n))
    fcfg = profile("ci").features
    assert len(np.unique(window_blocks(rects, fcfg), axis=0)) > 4
    dense = image_rectangle_features(rgb, depth, rects, w, fcfg, device="cpu")
    for variant in ("sae+bnsae", "bnsae+bnsae"):
        model = build_model(variant, hidden=(32, 16), generator=torch.Generator().manual_seed(0)).eval()
        want = model.decision_function(dense).numpy()
        evs = [Evaluator(w, model, fcfg, batch=b, device="cpu") for b in (23, 4096)]
        for e in evs:
            got = window_margins([e], rgb, depth, rects)[0]
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
            assert np.argmax(got) == np.argmax(want)
        np.testing.assert_array_equal(evs[0].margin(rgb, depth, rects), window_margins([evs[0]], rgb, depth, rects)[0])


def test_small_blocks_are_scored_with_the_smallest_larger_block_holding_them():
    """_merge_small_blocks: a block with fewer windows than ``small`` takes the smallest block of
    enough windows that holds it (rows and columns), else the whole crop; large blocks stay."""
    from bnsae.detection import _merge_small_blocks
    wide, mid, tiny, tall = (10, 14, 0, 24), (8, 16, 0, 24), (11, 13, 0, 24), (0, 24, 10, 14)
    blocks = np.array([wide] * 5 + [mid] * 6 + [tiny] * 2 + [tall] * 1)
    got = _merge_small_blocks(blocks, 24, small=5)
    assert [tuple(b) for b in got] == [wide] * 5 + [mid] * 6 + [wide] * 2 + [(0, 24, 0, 24)]
    assert [tuple(b) for b in _merge_small_blocks(blocks, 24, small=1)] == [tuple(b) for b in blocks]
