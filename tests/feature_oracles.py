"""Oracles of Lenz's feature steps (docs/method.md s.3): slow, readable, one rectangle at a time.

Each function does one step the obvious way, in numpy float64, written from the step's
definition rather than from the batched torch code of :mod:`bnsae.features`. The tests in
``tests/test_features.py`` run the production steps and these side by side on the same input.
Nothing in the library imports this module.
"""
from __future__ import annotations

import math

import numpy as np

YUV = np.array([[0.30, 0.5881, 0.1118],      # Lenz step 5: Y, U, V from R, G, B
                [-0.15, -0.2941, 0.3882],
                [0.35, -0.2941, -0.0559]])
YUV_DIVISORS = np.array([255.0, 128.0, 128.0])


# --------------------------------------------------------------------------- step 2: crop geometry
def crop_frame(rect):
    """Origin, unit axes and side lengths of one rectangle's crop: columns along p2 -> p1 at
    Lenz's angle atan2(y1 - y2, x1 - x2), rows at that angle + 90 degrees (image coordinates,
    y down); the origin is the p2-side corner from which p3's side lies along +rows."""
    p1, p2, p3 = (np.asarray(rect[i], dtype=np.float64) for i in range(3))
    angle = math.atan2(p1[1] - p2[1], p1[0] - p2[0])
    ex = np.array([math.cos(angle), math.sin(angle)])
    ey = np.array([-math.sin(angle), math.cos(angle)])
    w, h = np.hypot(*(p1 - p2)), np.hypot(*(p3 - p2))
    origin = p2 if (p3 - p2) @ ey >= 0 else p2 - h * ey
    return origin, ex, ey, w, h


def sample_points(rect, S, keep_aspect=True):
    """Image coordinates (S,S,2) of the crop's sample centres, whether each lies inside the
    rectangle (S,S), and the image pixels per crop pixel along columns and rows."""
    o, ex, ey, w, h = crop_frame(rect)
    if keep_aspect:
        sx = sy = max(w, h) / S
        offx, offy = (S * sx - w) / 2, (S * sy - h) / 2      # short side centred
    else:
        sx, sy, offx, offy = w / S, h / S, 0.0, 0.0
    xy = np.zeros((S, S, 2))
    inside = np.zeros((S, S), bool)
    for i in range(S):                                       # crop row
        for j in range(S):                                   # crop column
            cx, cy = (j + 0.5) * sx - offx, (i + 0.5) * sy - offy
            xy[i, j] = o + cx * ex + cy * ey
            inside[i, j] = 0 <= cx <= w and 0 <= cy <= h
    return xy, inside, sx, sy


def area_halve(img):
    """One mip level: means of 2x2 blocks (the last block of an odd side averages what exists)."""
    H, W = img.shape[:2]
    out = np.zeros(((H + 1) // 2, (W + 1) // 2) + img.shape[2:])
    for r in range(out.shape[0]):
        for c in range(out.shape[1]):
            out[r, c] = img[2 * r:2 * r + 2, 2 * c:2 * c + 2].mean((0, 1))
    return out


def bilinear(img, x, y):
    """``img`` (H,W,C) at (x = column, y = row), clamped to the border."""
    H, W = img.shape[:2]
    x, y = min(max(x, 0.0), W - 1.0), min(max(y, 0.0), H - 1.0)
    c0, r0 = int(math.floor(x)), int(math.floor(y))
    c1, r1 = min(c0 + 1, W - 1), min(r0 + 1, H - 1)
    a, b = x - c0, y - r0
    return ((1 - a) * (1 - b) * img[r0, c0] + a * (1 - b) * img[r0, c1]
            + (1 - a) * b * img[r1, c0] + a * b * img[r1, c1])


def crop(img, rect, S, levels=3, keep_aspect=True):
    """Lenz steps 2 and 6's geometry for one rectangle of ``img`` (H,W,C): the bilinear samples
    (C,S,S) of the mip level nearest the sampling step, the inside-rectangle-and-image flag
    (S,S) and the step (sx, sy)."""
    pyramid = [np.asarray(img, dtype=np.float64)]
    while len(pyramid) <= levels and min(pyramid[-1].shape[:2]) >= 2:
        pyramid.append(area_halve(pyramid[-1]))
    H, W = img.shape[:2]
    xy, inside, sx, sy = sample_points(rect, S, keep_aspect)
    lvl = int(np.clip(np.round(np.log2(max(sx, sy))), 0, len(pyramid) - 1))
    f = 2.0 ** lvl
    out = np.zeros((img.shape[2], S, S))
    for i in range(S):
        for j in range(S):
            x, y = xy[i, j]
            inside[i, j] &= -0.5 <= x <= W - 0.5 and -0.5 <= y <= H - 0.5
            out[:, i, j] = bilinear(pyramid[lvl], (x + 0.5) / f - 0.5, (y + 0.5) / f - 0.5)
    return out, inside, sx, sy


# --------------------------------------------------------------------------- step 3: depth
def masked_depth(dv, v, inside):
    """Depth (S,S) from the crops of ``d * valid`` and ``valid``, and its mask: valid where
    crop(valid) > 0.5 inside the rectangle, 0 elsewhere."""
    m = (v > 0.5) & inside
    return np.where(m, dv / np.maximum(v, 0.5), 0.0), m


def remove_depth_outliers(d, m, sigma=4.0, passes=2):
    """Lenz step 3 on one patch: ``passes`` times {minus the mean of the kept samples, samples
    further than ``sigma`` standard deviations masked out, minus the mean again}; 0 outside."""
    d, m = np.asarray(d, dtype=np.float64).copy(), np.asarray(m, bool).copy()
    for _ in range(passes):
        if not m.any():
            break
        d -= d[m].mean()
        std = d[m].std()
        m &= np.abs(d) <= sigma * std
        if m.any():
            d -= d[m].mean()
    return np.where(m, d, 0.0), m


def _resize_bilinear(img, shape):
    """``img`` (h,w) resized to ``shape`` with half-pixel centres (sources below 0 clamp to 0)."""
    def taps(n_in, n_out):
        src = np.maximum((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0.0)
        i0 = np.floor(src).astype(int)
        return i0, np.minimum(i0 + 1, n_in - 1), src - i0
    r0, r1, br = taps(img.shape[0], shape[0])
    c0, c1, bc = taps(img.shape[1], shape[1])
    rows = img[r0] * (1 - br)[:, None] + img[r1] * br[:, None]
    return rows[:, c0] * (1 - bc) + rows[:, c1] * bc


def fill_holes(d, m):
    """Push-pull hole filling of one patch: masked 2x2 means down to 1x1, then from the top each
    level's empty cells take the bilinear upsampling of the coarser filled level."""
    levels = [(np.where(m, d, 0.0), np.asarray(m, np.float64))]
    while levels[-1][1].size > 1:
        dw, w = levels[-1]
        levels.append((area_halve(dw), area_halve(w)))
    dw, w = levels[-1]
    filled = np.where(w > 1e-6, dw / np.maximum(w, 1e-12), 0.0)
    for dw, w in reversed(levels[:-1]):
        up = _resize_bilinear(filled, dw.shape)
        filled = np.where(w > 1e-6, dw / np.maximum(w, 1e-12), up)
    return filled


# --------------------------------------------------------------------------- steps 4, 5
def patch_normals(z_m, sx, sy):
    """Lenz step 4 on one filled patch (metres): MATLAB ``surfnorm`` of the depth in mm, the
    gradient (central differences, one-sided at the edges: ``np.gradient``) per image pixel,
    n = (-dz/dx, -dz/dy, 1) / |.| -> (3,S,S)."""
    gy, gx = np.gradient(np.asarray(z_m, np.float64) * 1000.0)
    gx, gy = gx / sx, gy / sy
    n = np.stack([-gx, -gy, np.ones_like(gx)])
    return n / np.linalg.norm(n, axis=0)


def rgb_to_yuv(rgb):
    """Lenz step 5 per pixel: (..., 3) RGB 0..255 -> Y/255, U/128, V/128."""
    return (np.asarray(rgb, np.float64) @ YUV.T) / YUV_DIVISORS


# --------------------------------------------------------------------------- steps 7-9
def network_input(x, mask, mean, scale, thr=0.75, floor=0.010, min_visible=0.6, S=24):
    """Lenz steps 7-9 for one rectangle's features ``x`` (7*S*S,) and soft ``mask``: case-wise
    depth whitening (block minus its masked mean over max(masked std, ``floor``)), training-set
    whitening ``(x - mean) / scale[channel]``, masked entries 0, each channel times
    1 / max(visible fraction, ``min_visible``)."""
    x = np.asarray(x, np.float64).reshape(7, S * S).copy()
    b = np.asarray(mask).reshape(7, S * S) > thr
    d, bd = x[0], b[0]
    if bd.any():
        d -= d[bd].mean()
        d /= max(d[bd].std(), floor)
    else:
        d /= floor
    out = (x - np.asarray(mean, np.float64).reshape(7, -1)) / np.asarray(scale, np.float64)[:, None]
    out = np.where(b, out, 0.0)
    return (out / np.maximum(b.mean(1, keepdims=True), min_visible)).ravel()
