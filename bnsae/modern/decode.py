"""Grasps from the four predicted maps, as GG-CNN and GR-ConvNet read them.

Morrison et al. (RSS 2018, Sec. IV-C) and Kumra et al. (IROS 2020, Sec. V) smooth the maps
with a Gaussian filter and take grasps at the quality map's local maxima
(docs/modern.md: sigma 2 on quality and angle, sigma 1 on width; maxima at least
20 px apart, above quality 0.2); the angle is ``θ = atan2(sin 2θ, cos 2θ) / 2``, the opening
``width map * 150`` and the plate length half the opening (GR-ConvNet's evaluation).

Two choices of this project: the angle is smoothed as the vector ``(cos 2θ, sin 2θ)`` (its two
maps smoothed, then ``atan2``), which does not blur across the wrap-around at ±90° as
smoothing θ itself would; and when no maximum clears the threshold the single best maximum is
kept, so that every image gets a top-1 grasp (the metric then judges it). Local maxima are
found by a max filter of side ``2 * min_distance + 1`` in torch (the test of
``skimage.feature.peak_local_max``, which this project does not depend on), excluding
``min_distance`` px at the border as it does by default.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch.nn import functional as F

from .targets import decode_angle


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian smoothing of maps ``(B, C, H, W)`` (kernel radius 4 sigma, reflected
    borders); ``sigma <= 0`` returns ``x``."""
    if sigma <= 0:
        return x
    r = max(1, int(math.ceil(4 * sigma)))
    t = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    b, c, h, w = x.shape
    y = x.reshape(b * c, 1, h, w)
    y = F.conv2d(F.pad(y, (r, r, 0, 0), mode="reflect"), k.view(1, 1, 1, -1))
    y = F.conv2d(F.pad(y, (0, 0, r, r), mode="reflect"), k.view(1, 1, -1, 1))
    return y.reshape(b, c, h, w)


def local_maxima(q: torch.Tensor, min_distance: int, threshold: float, num: int):
    """Local maxima of one quality map ``(H, W)``: ``(rows, cols, values)`` best first, at most
    ``num``, each the largest value within ``min_distance`` px (a square window), above
    ``threshold``, not within ``min_distance`` px of the border. With none above the threshold,
    the best local maximum alone (module docstring)."""
    h, w = q.shape
    md = int(min_distance)
    pooled = F.max_pool2d(q[None, None], 2 * md + 1, stride=1, padding=md)[0, 0]
    peak = q >= pooled
    if md > 0 and h > 2 * md and w > 2 * md:
        border = torch.zeros_like(peak)
        border[md:h - md, md:w - md] = True
        peak &= border
    vals = torch.where(peak, q, torch.full_like(q, -math.inf)).reshape(-1)
    n = int(peak.sum())
    if n == 0:                                     # flat map: the global maximum
        i = int(torch.argmax(q))
        return (torch.tensor([i // w]), torch.tensor([i % w]), q.reshape(-1)[i:i + 1])
    top_v, top_i = torch.topk(vals, min(num, n))
    keep = top_v > threshold
    if not bool(keep.any()):
        keep[0] = True
    top_v, top_i = top_v[keep], top_i[keep]
    return top_i // w, top_i % w, top_v


def decode_grasps(maps: torch.Tensor, width_scale: float = 150.0, quality_sigma: float = 2.0,
                  angle_sigma: float = 2.0, width_sigma: float = 1.0, min_distance: int = 20,
                  threshold: float = 0.2, num: int = 5, height_ratio: float = 0.5) -> dict:
    """Grasps of one image's predicted maps ``(4, H, W)`` (quality, cos 2θ, sin 2θ, width), in
    the maps' pixel coordinates, best quality first: a dict of numpy arrays ``cx, cy, theta,
    width`` (opening, px), ``height`` (``height_ratio * width``) and ``quality``. Pass the
    distances (``min_distance``, ``width_scale``) in the maps' pixels."""
    m = maps.detach().float()[None]
    q = gaussian_blur(m[:, :1], quality_sigma)[0, 0]
    ang = gaussian_blur(m[:, 1:3], angle_sigma)[0]
    wid = gaussian_blur(m[:, 3:4], width_sigma)[0, 0]
    rows, cols, vals = local_maxima(q, min_distance, threshold, num)
    theta = decode_angle(ang[0, rows, cols], ang[1, rows, cols])
    width = (wid[rows, cols] * width_scale).clamp_min(1.0)
    out = {"cx": cols.float(), "cy": rows.float(), "theta": theta, "width": width,
           "height": width * height_ratio, "quality": vals}
    return {k: np.asarray(v.cpu(), dtype=np.float64) for k, v in out.items()}
