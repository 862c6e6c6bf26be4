"""End to end: a model trained on synthetic scenes finds the only graspable place of a
constructed image (features -> Algorithm 1 -> Lenz search -> rectangle metric)."""
import dataclasses

import cv2
import numpy as np
import pytest

from bnsae.config import profile
from bnsae.data.cornell import rects_from_params
from bnsae.detection import Evaluator, detect
from bnsae.features import FeatureSet, prepare_inputs, raw_rectangle_features, casewise_depth_whiten
from bnsae.metrics import rectangle_metric
from bnsae.training import train_model

H, W = 480, 640
BAR_W = 22          # px across the bar


def _scene(rng, cx, cy, axis_deg, length=150):
    """Table (tilted range, textured) with one dark bar standing 3 cm above it."""
    yy, xx = np.mgrid[0:H, 0:W]
    table = (0.9 + 0.0015 * yy).astype(np.float32)
    bg = np.clip(rng.normal(185, 12, (H, W, 3)), 0, 255).astype(np.uint8)
    box = cv2.boxPoints(((cx, cy), (length, BAR_W), axis_deg)).astype(np.int32)
    m = np.zeros((H, W), np.uint8)
    cv2.fillPoly(m, [box], 1)
    m = m.astype(bool)
    rgb = bg.copy()
    rgb[m] = (40, 60, 150)
    depth = table.copy()
    depth[m] -= 0.03
    depth += rng.normal(0, 0.0008, depth.shape).astype(np.float32)
    return rgb, depth, bg, m


def _grasps(cx, cy, axis_deg, offsets, width=44, height=20):
    """Rectangles across the bar (closing direction perpendicular to its axis) at ``offsets`` along it."""
    a, off = np.broadcast_arrays(np.radians(axis_deg), np.asarray(offsets, float))
    return rects_from_params(cx + off * np.cos(a), cy + off * np.sin(a), a + np.pi / 2, width, height)


def _training_set(n_images=28, seed=0):
    rng = np.random.default_rng(seed)
    xs, ms, ys, ids, rects_all = [], [], [], [], []
    cfg = profile("ci").features
    for i in range(n_images):
        cx, cy, ang = rng.uniform(220, 420), rng.uniform(170, 310), rng.uniform(0, 180)
        rgb, depth, _, _ = _scene(rng, cx, cy, ang)
        pos = _grasps(cx, cy, ang + rng.normal(0, 5, 6), rng.uniform(-50, 50, 6),
                      rng.uniform(38, 52, 6), rng.uniform(16, 24, 6))
        a = np.radians(ang)
        along = rects_from_params(cx, cy, a + rng.normal(0, 5, 2), rng.uniform(38, 52, 2), 20)  # along the bar
        narrow = _grasps(cx, cy, ang, rng.uniform(-50, 50, 2), width=rng.uniform(8, 14, 2))    # inside the bar
        far = rects_from_params(cx + rng.choice([-1, 1], 2) * rng.uniform(110, 160, 2),
                                cy + rng.uniform(-90, 90, 2), rng.uniform(0, np.pi, 2), 44, 20)  # table only
        neg = np.concatenate([along, narrow, far])
        r = np.concatenate([pos, neg]).astype(np.float32)
        raw = raw_rectangle_features(rgb[None], depth[None], r, np.zeros(len(r), int), cfg, device="cpu")
        x, m = raw.flat()
        xs.append(casewise_depth_whiten(x, m, cfg).numpy())
        ms.append(m.numpy())
        ys.append(np.r_[np.ones(len(pos)), np.zeros(len(neg))].astype(np.int64))
        ids.append(np.full(len(r), i))
        rects_all.append(r)
    n = sum(len(y) for y in ys)
    return FeatureSet(np.concatenate(xs), np.concatenate(ms), np.concatenate(ys), np.concatenate(ids),
                      np.zeros(n, np.int64), np.zeros(n, np.int64), np.concatenate(rects_all))


@pytest.mark.slow
def test_trained_model_detects_the_only_graspable_place():
    prof = profile("ci")
    fs = _training_set()
    x, m, _, _, whitener = prepare_inputs(fs, None, prof.features)
    res = train_model("sae+bnsae", x, m, fs.y, prof=prof, seed=0, device="cpu", progress=False)
    train_acc = float((res.model.predict(__import__("torch").as_tensor(x)).numpy() == fs.y).mean())
    assert train_acc > 0.85, train_acc
    ev = Evaluator(whitener, res.model, prof.features, device="cpu")
    rng = np.random.default_rng(123)
    cx, cy, ang = 330.0, 250.0, 30.0            # the bar; every grasp across it is a correct answer
    rgb, depth, bg, bar = _scene(rng, cx, cy, ang)
    # the evaluator and the search, without ranking smoothing: at the CI profile's 20 px stride a
    # smoothing neighbourhood is as wide as this 22 px bar (smoothing is tested in test_detection.py)
    det = detect(rgb, depth, ev, dataclasses.replace(prof.search, smooth="none"), background=bg)
    gt = _grasps(cx, cy, ang, np.arange(-60, 61, 10.0))
    match = rectangle_metric(det.top, gt)
    assert match.correct, (det.top, match)
    # the detected centre lies on the bar
    c = det.top.mean(0).round().astype(int)
    assert bar[c[1], c[0]]
