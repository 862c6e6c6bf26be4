"""Lenz's 7-channel rectangle features, batched in torch, and training-set whitening.

Implements METHOD.md section 3 (Lenz, Lee & Saxena, IJRR 2015, and their MATLAB
release) for *all* rectangles of a batch of images in one pass:

==========  ===================================================================
Lenz step   here
==========  ===================================================================
1 depth     ``depth`` arrays in metres (0 = no data), range or z (``cfg.depth_source``)
2 crop      :func:`crop_rectangles`: affine sampling grids + ``grid_sample``
3 outliers  :func:`remove_depth_outliers` (two passes, 4 std), :func:`fill_holes`
4 normals   :func:`patch_normals` (gradient over the pixel grid, crop frame) or
            Open3D normals on the 3-D points (:func:`open3d_normal_image`)
5 colour    :func:`rgb_to_yuv` with Lenz's constants, Y/255, U/128, V/128
6 resize    mip-mapped bilinear sampling at ``oversample * 24`` (area prefilter), keep aspect
7 whiten    :func:`casewise_depth_whiten` (per rectangle) + :class:`FeatureWhitener`
8 order     ``D, Y, U, V, Nx, Ny, Nz`` blocks of 576, each 24x24 block row-major
9 masks     :func:`scaled_mask`, :func:`network_input`
==========  ===================================================================

Design decisions (see also the docstrings):

* **Presets** (``cfg.preset``, docs/features.md). ``"default"``: the batched pipeline
  described below. ``"lenz"``: steps 2-6 as Lenz's MATLAB code runs them
  (:mod:`bnsae.lenz`, native resolution, 1-based pixels), through the same entry points;
  whitening (steps 7-9) is shared.

* **Crop geometry** (docs/features.md). The crop is always a proper rotation of the
  image, never its mirror image, whatever the file's vertex winding: crop x
  (columns) runs along ``p2->p1`` (Lenz's rotation angle ``atan2(y1-y2, x1-x2)``),
  crop y (rows) along ``ex`` turned by +90 degrees in image coordinates,
  ``ey = (-ex_y, ex_x)``; crop pixel (0, 0) has its corner at the p2-side corner
  with the smaller ``ey`` coordinate (:func:`_rect_frames`). Before FEATURE_VERSION 4
  rows ran along ``p2->p3``, which mirrored the patch for one winding.
  With ``keep_aspect`` one crop pixel spans ``max(w, h) / S`` image pixels in both
  directions and the content is centred, the short side zero-padded (Lenz step 6).
  Image pixel ``(col, row)`` has its centre at ``x = col, y = row``.
* **Antialiasing / resize.** Lenz resizes the native-resolution patch with
  bicubic interpolation and antialiasing. Here (``cfg.antialias = "mipmap"``)
  each image is turned into an area-averaged pyramid (2x2 means, levels 1/2,
  1/4, 1/8, all in one tensor with the full-resolution image) and each
  rectangle is sampled bilinearly at ``oversample * 24`` points per side from
  the level nearest its sampling step (``round(log2(image px per crop px))``):
  the level's box prefilter matches the output pixel's footprint within a
  factor sqrt(2). With ``oversample > 1`` the samples are then area-averaged
  (``avg_pool2d``) down to 24. ``crop_rectangles`` does the same with
  ``mipmap=True``; by default it only oversamples and area-averages.
  Against a per-rectangle OpenCV reference (native-resolution crop, INTER_AREA
  resize; ``benchmarks/features.py``) the channels correlate at 0.94-0.999
  (Nz 0.79: it is 1 - O(gradient^2), nearly constant, so small differences
  dominate its variance).
* **Processing resolution.** Steps 3-4 (outliers, hole filling, normals) run on
  the ``oversample * 24`` sampling grid of the (prefiltered) image, not at
  native resolution as in Lenz: a one-pixel depth spike in a long rectangle is
  averaged with its neighbours by the pyramid before the 4-std test.
* **Hole filling.** Lenz fills holes by linear then nearest interpolation
  (``griddata``). Here: a push-pull pyramid (masked 2x2 averages down to 1x1,
  then each level's holes take the bilinear upsampling of the coarser filled
  level). Inside a hole this is a smooth interpolation of the surrounding valid
  depth; beyond the valid region (padding, image border) it extrapolates
  roughly like nearest neighbour. Batched over all rectangles.
* **Normal units.** Lenz calls ``surfnorm`` on the native-resolution patch with
  depth in millimetres, i.e. the gradient is *mm of depth per image pixel*. We
  keep exactly that: the crop-grid gradient (MATLAB ``gradient``: central
  differences, one-sided at the edges) is divided by the crop's image pixels per
  crop pixel, depth is converted to mm, and ``n = (-dD/dx, -dD/dy, 1) / |.|``
  (pointing to larger depth, as ``surfnorm`` on a depth map). Components are in
  the crop frame (x along ``ex``, y along ``ey``), so rotating image and
  rectangle together leaves them unchanged. With ``cfg.normals == "open3d"``
  normals estimated on the point cloud are oriented towards the camera, negated
  to the same convention (+z away from the camera), rasterised per pixel and
  rotated in-plane into the crop frame (assuming camera x, y run along image
  columns, rows); images without a point cloud fall back to patch normals.
* **Depth masks.** Depth is sampled as ``crop(d * valid) / crop(valid)`` so holes
  do not bleed into the interpolation; a sample is valid if ``crop(valid) > 0.5``
  and it lies inside rectangle and image. Outliers are removed from this binary
  mask at the sampling resolution; the 24x24 depth mask is its area average
  (soft), the colour mask is the area average of the inside-rectangle indicator
  (only the padding and off-image parts are masked). Normals share the depth mask.
* **Speed (fast batched path, FEATURE_VERSION 2).** :func:`raw_rectangle_features`
  and :func:`image_rectangle_features` share :func:`_extract`, which runs steps
  2-6 on chunks of rectangles (default 1024; 512-4096 measured within a few per
  cent) with few, large, mostly in-place float32 ops on preallocated outputs:
  the per-image channel atlas (d*valid, valid, Y, U, V [, normals] and the mip
  levels) is stored channels-last so one ``grid_sample`` samples all channels
  (1.5x faster than planar); the sampling grid is one batched matrix product
  ``[j, i, 1] @ theta`` per chunk, clamped only for rectangles near an image or
  level border; the outlier statistics are plain sums (depth kept centred and
  zero outside the mask); the push-pull pyramid is one matrix product for all
  coarse levels plus one small product per upsampling level (linear maps built
  once from ``avg_pool2d``/``interpolate``); normals are written straight into
  the output channels. Step 7-9 (case-wise depth whitening, training
  whitening, mask rescaling) are fused for detection. Values equal the
  step-by-step functions up to float32 rounding (tests). **Threads**: the
  feature code runs with one intra-op thread per thread; chunks are spread
  over ``torch.get_num_threads()`` worker threads of the caller (chunk-level
  parallelism; ``BNSAE_FEATURE_WORKERS`` overrides). On the 2-core machine,
  torch's 2-thread intra-op parallelism of the same ops was 2-10x *slower*
  than 1 thread whenever other processes loaded the cores (OpenMP barrier
  spinning), and ``grid_sample`` parallelises only over its batch of 1; see
  :func:`_run_chunks`. :func:`image_rectangle_features` keeps the last image's
  atlas (keyed by a SHA-1 of its bytes), so detection's batches share it.
* **Table plane** (``cfg.remove_table_plane``): the ``d.tiff`` range of a flat
  table is not linear in pixel coordinates, so :func:`fit_table_surface` fits a
  *quadratic* surface in pixel coordinates to a 4-px subsample, seeded on the
  central quarter of the image and refined with shrinking inlier thresholds
  (5 cm ... 1 cm), and subtracts it before cropping (per-rectangle means are
  removed later anyway).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from . import config
from .config import CHANNELS, FeatureConfig
from .data.cornell import root_fingerprint
from .rectangles import rect_frames

FEATURE_VERSION = 4          # bump when the feature computation changes (cache key); 2: fast batched path; 3: table fit by normal equations (rounding-level); 4: crop frame a proper rotation (no mirrored crops), presets
YUV_MATRIX = np.array([[0.30, 0.5881, 0.1118],
                       [-0.15, -0.2941, 0.3882],
                       [0.35, -0.2941, -0.0559]], dtype=np.float64)   # Lenz step 5
YUV_SCALE = np.array([255.0, 128.0, 128.0])

__all__ = [
    "crop_rectangles", "rgb_to_yuv", "remove_depth_outliers", "fill_holes", "patch_normals",
    "fit_table_surface", "open3d_normal_image", "RawFeatures", "raw_rectangle_features",
    "casewise_depth_whiten", "binarize", "scaled_mask", "network_input", "FeatureWhitener",
    "FeatureSet", "dataset_features", "prepare_inputs", "image_rectangle_features",
    "channel_slice", "CHANNELS",
]


def _default_cfg(cfg: FeatureConfig | None) -> FeatureConfig:
    return cfg if cfg is not None else config.profile().features


def _dev(device):
    return torch.device(device) if device is not None else config.device()


def channel_slice(name_or_index) -> slice:
    """Columns of channel ``D``/``Y``/.../``Nz`` (or 0..6) in a flattened (N, 4032) array."""
    c = CHANNELS.index(name_or_index) if isinstance(name_or_index, str) else int(name_or_index)
    return slice(c * 576, (c + 1) * 576)


# =========================================================================== step 2: crop
def _rect_frames(rects: torch.Tensor):
    """The crop frame of each rectangle (Lenz step 2): :func:`bnsae.rectangles.rect_frames`."""
    return rect_frames(rects)


def _sample_grid(rects: torch.Tensor, size: int, keep_aspect: bool):
    """Image coordinates (N,S,S,2) of the S x S sample centres, inside-rectangle flag,
    and image pixels per crop pixel along crop x and y (Lenz step 2 + 6 geometry)."""
    o, ex, ey, w, h = _rect_frames(rects)
    t = torch.arange(size, device=rects.device, dtype=rects.dtype) + 0.5
    if keep_aspect:
        s = torch.maximum(w, h) / size
        sx = sy = s
        offx, offy = (size * s - w) / 2, (size * s - h) / 2
    else:
        sx, sy = w / size, h / size
        offx = offy = torch.zeros_like(w)
    cx = t[None, :] * sx[:, None] - offx[:, None]        # (N,S) crop-frame x in image px
    cy = t[None, :] * sy[:, None] - offy[:, None]        # (N,S)
    ins_x = (cx >= 0) & (cx <= w[:, None])
    ins_y = (cy >= 0) & (cy <= h[:, None])
    inside = ins_y[:, :, None] & ins_x[:, None, :]        # (N,S,S) rows = crop y
    xy = (o[:, None, None, :] + cx[:, None, :, None] * ex[:, None, None, :]
          + cy[:, :, None, None] * ey[:, None, None, :])  # (N,S,S,2)
    return xy, inside, sx, sy


_FREE_BUFFERS: list = []            # a few large scratch tensors kept for reuse (no fresh page faults)
_FREE_LOCK = threading.Lock()


def _take_buffer(shape, device, dtype=torch.float32) -> torch.Tensor:
    shape = tuple(int(v) for v in shape)
    with _FREE_LOCK:
        for i, t in enumerate(_FREE_BUFFERS):
            if tuple(t.shape) == shape and t.dtype == dtype and t.device == torch.device(device):
                return _FREE_BUFFERS.pop(i)
    return torch.empty(shape, device=device, dtype=dtype)


def _give_buffer(t: torch.Tensor, keep: int = 2) -> None:
    with _FREE_LOCK:
        _FREE_BUFFERS.append(t)
        del _FREE_BUFFERS[:-keep]


class _Atlas:
    """B images (B,C,H,W) and their area-averaged mip levels 1..L in one (1,C,B*R,W) tensor.

    Per image a block of R rows: level 0 (H x W), then level l (ceil(H/2^l) x
    ceil(W/2^l), left-aligned) below it. One ``grid_sample`` call then serves
    all rectangles of all images at any level; each sample is clamped to its
    own image and level so interpolation never reaches a neighbouring block.

    The tensor is stored channels-last (memory ``(B*R, W, C)``): the C values
    that one bilinear tap reads share a cache line, which makes ``grid_sample``
    about 1.5x faster on CPU than planar storage (same values). ``images`` may
    also be given channels-last as ``(B,H,W,C)`` with ``channels_last=True``.
    :meth:`empty` + writing :attr:`level0` + :meth:`build_levels` builds one
    without intermediate copies.
    """

    def __init__(self, images: torch.Tensor | None = None, levels: int = 0, channels_last: bool = False):
        if images is None:
            return
        hwc = images if channels_last else images.permute(0, 2, 3, 1)       # (B,H,W,C) view
        B, H, W, C = hwc.shape
        self._alloc(B, H, W, C, levels, hwc.device, hwc.dtype)
        self.level0.copy_(hwc)
        self.build_levels()

    @classmethod
    def empty(cls, B: int, H: int, W: int, C: int, levels: int, device, dtype=torch.float32) -> "_Atlas":
        at = cls()
        at._alloc(B, H, W, C, levels, device, dtype)
        return at

    def _alloc(self, B, H, W, C, levels, device, dtype):
        hs, ws = [H], [W]
        for _ in range(levels):
            if min(hs[-1], ws[-1]) < 2:
                break
            hs.append(-(-hs[-1] // 2))
            ws.append(-(-ws[-1] // 2))
        self.B, self.C, self.H, self.W = B, C, H, W
        self.heights, self.widths = hs, ws
        self.offsets = np.cumsum([0] + hs[:-1]).tolist()
        self.R = int(sum(hs))
        self.levels = len(hs) - 1
        self.blocks = _take_buffer((B, self.R, W, C), device, dtype)
        for h, w, off in zip(hs[1:], ws[1:], self.offsets[1:]):
            self.blocks[:, off:off + h, w:] = 0                              # unused part of level rows
        self.tensor = self.blocks.view(1, B * self.R, W, C).permute(0, 3, 1, 2)   # (1,C,B*R,W), channels-last
        self.level0 = self.blocks[:, :H]                                        # (B,H,W,C) view to fill

    def level(self, l: int) -> torch.Tensor:
        off = self.offsets[l]
        return self.blocks[:, off:off + self.heights[l], :self.widths[l]]

    def build_levels(self) -> None:
        """Levels 1..L as 2x2 area means (``avg_pool2d`` with ``ceil_mode``) of the level above."""
        for l in range(1, self.levels + 1):
            a, dst = self.level(l - 1), self.level(l)
            h, w = a.shape[1:3]
            if h % 2 == 0 and w % 2 == 0:                # 2x2 sums, in avg_pool2d's order, / 4
                torch.add(a[:, 0::2, 0::2], a[:, 0::2, 1::2], out=dst)
                dst.add_(a[:, 1::2, 0::2]).add_(a[:, 1::2, 1::2]).div_(4.0)
            else:
                dst.copy_(F.avg_pool2d(a.permute(0, 3, 1, 2), 2, ceil_mode=True).permute(0, 2, 3, 1))


def _sample(atlas: _Atlas, rects: torch.Tensor, image_index: torch.Tensor, size: int,
            keep_aspect: bool = True, mode: str = "bilinear"):
    """All rectangles of all images in one ``grid_sample`` call, no area averaging.

    With mip levels in ``atlas`` each rectangle is sampled from the level nearest
    to its sampling step (``round(log2(image px per crop px))``), so bilinear
    samples of an area-averaged level act as an antialiasing prefilter.
    Returns crops (N,C,S,S), binary ``inside`` (N,1,S,S) (inside rectangle and
    image) and the image pixels per crop pixel (sx, sy) of each rectangle.
    """
    N = rects.shape[0]
    dev = atlas.tensor.device
    if N == 0:
        z = atlas.tensor.new_zeros((0, atlas.C, size, size))
        return z, atlas.tensor.new_zeros((0, 1, size, size)), atlas.tensor.new_zeros(0), atlas.tensor.new_zeros(0)
    rects = rects.to(device=dev, dtype=torch.float32)
    image_index = image_index.to(device=dev, dtype=torch.long)
    xy, inside, sx, sy = _sample_grid(rects, size, keep_aspect)
    x, y = xy[..., 0], xy[..., 1]
    H, W = atlas.H, atlas.W
    in_img = (x >= -0.5) & (x <= W - 0.5) & (y >= -0.5) & (y <= H - 0.5)
    inside = (inside & in_img).unsqueeze(1).to(torch.float32)
    row0 = (image_index * atlas.R).to(torch.float32)
    if atlas.levels > 0:
        lvl = torch.round(torch.log2(torch.maximum(sx, sy).clamp_min(1e-6))).clamp(0, atlas.levels).long()
        f = torch.pow(2.0, lvl.to(torch.float32))[:, None, None]
        wl = torch.as_tensor(atlas.widths, device=dev, dtype=torch.float32)[lvl][:, None, None]
        hl = torch.as_tensor(atlas.heights, device=dev, dtype=torch.float32)[lvl][:, None, None]
        off = torch.as_tensor(atlas.offsets, device=dev, dtype=torch.float32)[lvl]
        x = torch.minimum(((x + 0.5) / f - 0.5).clamp_min(0), wl - 1)
        y = torch.minimum(((y + 0.5) / f - 0.5).clamp_min(0), hl - 1) + (row0 + off)[:, None, None]
    else:
        x = x.clamp(0, W - 1)
        y = y.clamp(0, H - 1) + row0[:, None, None]
    gx = x * (2.0 / max(W - 1, 1)) - 1.0
    gy = y * (2.0 / max(atlas.B * atlas.R - 1, 1)) - 1.0
    grid = torch.stack([gx, gy], dim=-1).reshape(1, N * size, size, 2)
    out = F.grid_sample(atlas.tensor, grid, mode=mode, padding_mode="border", align_corners=True)
    crops = out.reshape(atlas.C, N, size, size).transpose(0, 1)
    return crops, inside, sx, sy


def crop_rectangles(images: torch.Tensor, rects: torch.Tensor, image_index: torch.Tensor,
                    out_size: int, keep_aspect: bool = True, oversample: int = 1,
                    mode: str = "bilinear", mipmap: bool = False):
    """Oriented crops of all rectangles of a batch of images in one pass (Lenz steps 2, 6).

    ``images`` (B,C,H,W) float; ``rects`` (N,4,2) ``(x, y)`` vertices p1..p4;
    ``image_index`` (N,) which image each rectangle is in. Crop frame of
    :func:`_rect_frames` (columns along ``p2->p1``, a proper rotation). ``keep_aspect``: the
    long side becomes ``out_size``, the short side is zero-padded, centred;
    otherwise the rectangle is stretched to the square.

    Antialiasing (Lenz: bicubic with antialias when shrinking): samples are taken
    at ``oversample * out_size`` with ``mode`` interpolation and area-averaged
    (box filter, ``avg_pool2d``) down to ``out_size``; with ``mipmap=True`` they
    are also drawn from 2x2-area-averaged image levels matched to each
    rectangle's sampling step (what :func:`raw_rectangle_features` uses).

    Returns ``(crops (N,C,S,S), inside (N,1,S,S))``: crops are zero outside the
    rectangle/image; ``inside`` is the fraction of each output pixel's samples
    inside both (soft only at the padding edge when ``oversample > 1``).
    """
    k = max(int(oversample), 1)
    images = torch.as_tensor(images, dtype=torch.float32)
    atlas = _Atlas(images, levels=3 if mipmap else 0)
    crops, inside, _, _ = _sample(atlas, torch.as_tensor(rects), torch.as_tensor(image_index),
                                  out_size * k, keep_aspect, mode)
    crops = crops * inside
    if k > 1:
        crops = F.avg_pool2d(crops, k)
        inside = F.avg_pool2d(inside, k)
    return crops, inside


# =========================================================================== step 5: colour
def rgb_to_yuv(rgb: torch.Tensor) -> torch.Tensor:
    """(B,H,W,3) RGB 0..255 -> (B,3,H,W) float32 ``Y/255, U/128, V/128`` (Lenz step 5).

    Y = .3R + .5881G + .1118B, U = -.15R - .2941G + .3882B, V = .35R - .2941G - .0559B.
    """
    rgb = torch.as_tensor(rgb)
    m = torch.as_tensor(YUV_MATRIX / YUV_SCALE[:, None], dtype=torch.float32, device=rgb.device)
    yuv = rgb.to(torch.float32) @ m.T                  # (B,H,W,3)
    return yuv.permute(0, 3, 1, 2).contiguous()


# =========================================================================== step 3: depth
def _masked_mean(d: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    dims = tuple(range(1, d.dim()))
    return (d * m).sum(dims, keepdim=True) / m.sum(dims, keepdim=True).clamp_min(1.0)


def remove_depth_outliers(d: torch.Tensor, m: torch.Tensor, sigma: float = 4.0, passes: int = 2):
    """Lenz step 3, per rectangle: ``passes`` times {depth minus its masked mean,
    values with |d| > sigma * masked std masked out, mean removed again}.

    ``d``, ``m`` (N,...) with m in {0,1}; returns (d centred, new mask). Vectorised over N.
    """
    m = m.to(d.dtype)
    dims = tuple(range(1, d.dim()))
    for _ in range(passes):
        d = d - _masked_mean(d, m)
        n = m.sum(dims, keepdim=True).clamp_min(1.0)
        std = ((d * d * m).sum(dims, keepdim=True) / n).sqrt()
        m = m * (d.abs() <= sigma * std).to(d.dtype)
        d = d - _masked_mean(d, m)
    return d, m


def fill_holes(d: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Fill masked-out pixels of (N,1,S,S) ``d`` (weights ``m``) by push-pull (Lenz step 3).

    Push: masked 2x2 sums down to 1x1. Pull: from the coarsest level up, each
    level's pixels without data take the bilinear upsampling of the coarser
    filled level. Known pixels keep their value. All-empty patches become 0.
    A batched stand-in for Lenz's linear-then-nearest ``griddata`` filling.
    """
    m = m.to(d.dtype)
    levels = [(d * m, m)]
    while levels[-1][1].shape[-1] > 1 or levels[-1][1].shape[-2] > 1:
        dw, w = levels[-1]
        levels.append((F.avg_pool2d(dw, 2, ceil_mode=True), F.avg_pool2d(w, 2, ceil_mode=True)))
    dw, w = levels[-1]
    filled = dw / w.clamp_min(1e-12)
    for dw, w in reversed(levels[:-1]):
        up = F.interpolate(filled, size=dw.shape[-2:], mode="bilinear", align_corners=False)
        known = w > 1e-6
        filled = torch.where(known, dw / w.clamp_min(1e-12), up)
    return filled


def patch_normals(d_filled_m: torch.Tensor, sx: torch.Tensor, sy: torch.Tensor) -> torch.Tensor:
    """Surface normals (N,3,S,S) of a filled depth patch (N,1,S,S) in metres (Lenz step 4).

    As MATLAB ``surfnorm`` on Lenz's native-resolution patch with depth in mm:
    gradient (central differences, one-sided at the edges) in mm of depth per
    *image* pixel (crop-grid gradient divided by ``sx``/``sy``, the image pixels
    per crop pixel), ``n = (-dD/dx, -dD/dy, 1)`` L2-normalised, in the crop frame.
    """
    z = d_filled_m[:, 0] * 1000.0
    gx = torch.cat([z[:, :, 1:2] - z[:, :, 0:1], (z[:, :, 2:] - z[:, :, :-2]) * 0.5,
                    z[:, :, -1:] - z[:, :, -2:-1]], dim=2)
    gy = torch.cat([z[:, 1:2] - z[:, 0:1], (z[:, 2:] - z[:, :-2]) * 0.5, z[:, -1:] - z[:, -2:-1]], dim=1)
    gx = gx / sx.to(z.dtype)[:, None, None]
    gy = gy / sy.to(z.dtype)[:, None, None]
    inv = torch.rsqrt(gx * gx + gy * gy + 1.0)
    return torch.stack([-gx * inv, -gy * inv, inv], dim=1)


def fit_table_surface(depth: np.ndarray, step: int = 4, inlier_m=(0.05, 0.03, 0.02, 0.01, 0.01, 0.01)):
    """Robust per-image table model (option ``remove_table_plane``): a quadratic surface
    in pixel coordinates fitted to the valid depth of a ``step``-px subsample.

    Seeded on the central quarter of the image (where Cornell's table is), then
    refitted on all points within ``inlier_m`` metres of the previous fit
    (shrinking thresholds), so the object and off-table surfaces are rejected.
    Returns the fitted surface (H,W) float32 (metres).
    """
    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    yy, xx = np.mgrid[0:H:step, 0:W:step]
    z = depth[::step, ::step].ravel()
    x = (xx.ravel() - W / 2) / W
    y = (yy.ravel() - H / 2) / H

    def design(x, y):
        return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=-1)

    A = design(x, y)
    valid = z > 0
    inl = valid & (np.abs(x) < 0.25) & (np.abs(y) < 0.25)
    coef = np.zeros(6)
    for th in inlier_m:
        if inl.sum() < 12:
            break
        Ai = A[inl]                                   # least squares via the 6x6 normal equations
        coef = np.linalg.solve(Ai.T @ Ai + 1e-12 * np.eye(6), Ai.T @ z[inl])
        inl = valid & (np.abs(z - A @ coef) < th)
    # evaluate c0 + c1 x + c2 y + c3 x^2 + c4 xy + c5 y^2 on the full grid, separably
    xs = (np.arange(W) - W / 2) / W
    ys = (np.arange(H) - H / 2) / H
    col = coef[0] + coef[2] * ys + coef[5] * ys * ys                      # (H,)
    row = coef[1] * xs + coef[3] * xs * xs                                # (W,)
    return (col[:, None] + row[None, :] + coef[4] * ys[:, None] * xs[None, :]).astype(np.float32)


def open3d_normal_image(points: np.ndarray, radius: float = 0.01, max_nn: int = 30) -> np.ndarray:
    """Per-pixel normals (H,W,3) from per-pixel points (H,W,3) metres, NaN = none (Lenz step 4,
    3-D alternative): Open3D ``estimate_normals`` (hybrid radius/kNN), oriented towards the
    camera at the origin, then negated so +z points away from the camera like
    :func:`patch_normals`; zeros where there is no point."""
    import open3d as o3d
    pts = np.asarray(points, dtype=np.float64)
    H, W, _ = pts.shape
    flat = pts.reshape(-1, 3)
    ok = np.isfinite(flat).all(1)
    out = np.zeros_like(flat, dtype=np.float32)
    if ok.sum() >= 3:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(flat[ok]))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
        pc.orient_normals_towards_camera_location(np.zeros(3))
        out[ok] = -np.asarray(pc.normals, dtype=np.float32)
    return out.reshape(H, W, 3)


# =========================================================================== steps 1-6
@dataclass
class RawFeatures:
    """Per-rectangle features before whitening: ``x`` (N,7,S,S) float32 in channel order
    D (metres, outliers removed, mean removed), Y, U, V, Nx, Ny, Nz (crop frame);
    ``mask`` (N,7,S,S) float32 soft in [0, 1] (depth mask for D and normals,
    inside-rectangle mask for colour)."""
    x: torch.Tensor
    mask: torch.Tensor

    def flat(self):
        """(N, 7*S*S) views in the documented order (channel blocks, row-major)."""
        n = self.x.shape[0]
        return self.x.reshape(n, -1), self.mask.reshape(n, -1)


def _as_batch(a, dtype, device, ndim):
    if isinstance(a, np.ndarray):
        a = np.ascontiguousarray(a)
        a = a if a.flags.writeable else a.copy()
    t = torch.as_tensor(a)
    if t.dim() == ndim - 1:
        t = t.unsqueeze(0)
    return t.to(device=device, dtype=dtype)


def _image_channels(rgb, depth, cfg: FeatureConfig, points, device):
    """Per-image channel stack (B,C,H,W): d*valid, valid, Y, U, V [, n_x, n_y, n_z]
    plus a per-image flag whether Open3D normals exist (Lenz steps 1, 4, 5)."""
    depth_np = None
    if cfg.remove_table_plane:
        depth_np = np.asarray(depth.cpu() if torch.is_tensor(depth) else depth, dtype=np.float32)
        if depth_np.ndim == 2:
            depth_np = depth_np[None]
        valid = depth_np != 0
        depth_np = np.stack([np.where(v, d - fit_table_surface(d), 0.0) for d, v in zip(depth_np, valid)])
        dt = torch.as_tensor(depth_np.astype(np.float32), device=device)
        vt = torch.as_tensor(valid, device=device)
    else:
        dt = _as_batch(depth, torch.float32, device, 3)
        vt = dt != 0
    B, H, W = dt.shape
    if cfg.normals not in ("patch", "open3d"):
        raise ValueError(f"cfg.normals must be 'patch' or 'open3d', not {cfg.normals!r}")
    if cfg.antialias not in ("mipmap", "none"):
        raise ValueError(f"cfg.antialias must be 'mipmap' or 'none', not {cfg.antialias!r}")
    if cfg.preset not in config.FEATURE_PRESETS:
        raise ValueError(f"cfg.preset must be one of {config.FEATURE_PRESETS}, not {cfg.preset!r}")
    if cfg.preset == "lenz" and cfg.normals != "patch":
        raise ValueError("the 'lenz' feature preset computes normals from the depth patch (cfg.normals='patch')")
    levels = cfg.mip_levels if cfg.antialias == "mipmap" and cfg.preset == "default" else 0
    C = 8 if cfg.normals == "open3d" else 5
    atlas = _Atlas.empty(B, H, W, C, levels, device)
    l0 = atlas.level0                                                        # (B,H,W,C), written in place
    torch.mul(dt, vt, out=l0[..., 0])
    l0[..., 1] = vt
    rgb_t = _as_batch(rgb, torch.float32, device, 4)
    m = torch.as_tensor(YUV_MATRIX / YUV_SCALE[:, None], dtype=torch.float32, device=device)
    l0[..., 2:5] = (rgb_t.reshape(-1, 3) @ m.T).view(B, H, W, 3)             # Lenz step 5, as rgb_to_yuv
    has_o3d = torch.zeros(B, dtype=torch.bool, device=device)
    if cfg.normals == "open3d":
        if points is None:
            points = [None] * B
        elif not isinstance(points, (list, tuple)):
            p = np.asarray(points.cpu() if torch.is_tensor(points) else points)
            points = list(p[None] if p.ndim == 3 else p)
        l0[..., 5:8] = 0
        for b, p in enumerate(points):
            if p is not None:
                l0[b, ..., 5:8] = torch.as_tensor(open3d_normal_image(p), device=device)
                has_o3d[b] = True
    atlas.build_levels()
    return atlas, has_o3d


_GRID_BASES: dict = {}


def _grid_base(size: int, device) -> torch.Tensor:
    """(S*S, 3) rows ``[j, i, 1]`` (column, row, 1) of the S x S sample lattice, row-major."""
    key = (int(size), str(device))
    if key not in _GRID_BASES:
        t = torch.arange(size, dtype=torch.float32)
        _GRID_BASES[key] = torch.stack([t.repeat(size), t.repeat_interleave(size), torch.ones(size * size)],
                                       1).to(device)
    return _GRID_BASES[key]


def _fast_grid(atlas: _Atlas, rects: torch.Tensor, image_index: torch.Tensor, size: int):
    """``grid_sample`` grid (n,S,S,2) of the keep-aspect crops, inside flag (n,S,S) float32
    and image pixels per crop pixel ``s`` (n,): the geometry of :func:`_sample_grid` and
    :func:`_sample` (mip level, per-block clamping) folded into one per-rectangle affine map
    and one clamp, a handful of tensor ops per chunk."""
    dev = atlas.tensor.device
    n = rects.shape[0]
    o, ex, ey, w, h = _rect_frames(rects)
    s = torch.maximum(w, h) / size
    offx, offy = (size * s - w) / 2, (size * s - h) / 2
    t = torch.arange(size, device=dev, dtype=torch.float32)
    # crop-frame coordinates of the sample centres; inside-rectangle flag is separable
    cx = (t[None, :] + 0.5) * s[:, None] - offx[:, None]                      # (n,S) along ex
    cy = (t[None, :] + 0.5) * s[:, None] - offy[:, None]                      # (n,S) along ey
    ins_x = ((cx >= 0) & (cx <= w[:, None])).to(torch.float32)
    ins_y = ((cy >= 0) & (cy <= h[:, None])).to(torch.float32)
    inside = ins_y[:, :, None] * ins_x[:, None, :]                            # (n,S,S), rows = crop y
    # image coordinates: xy(i, j) = a0 + j * du + i * dv
    a0 = o + (0.5 * s - offx)[:, None] * ex + (0.5 * s - offy)[:, None] * ey
    du, dv = s[:, None] * ex, s[:, None] * ey
    # samples off the image: only rectangles with a vertex off the image need the test
    H, W = atlas.H, atlas.W
    vx, vy = rects[..., 0], rects[..., 1]
    off_img = ((vx < -0.5) | (vx > W - 0.5) | (vy < -0.5) | (vy > H - 0.5)).any(1)
    if bool(off_img.any()):
        sel = torch.nonzero(off_img).squeeze(1)
        xy = (a0[sel, None, None, :] + t[None, None, :, None] * du[sel, None, None, :]
              + t[None, :, None, None] * dv[sel, None, None, :])
        x, y = xy[..., 0], xy[..., 1]
        in_img = (x >= -0.5) & (x <= W - 0.5) & (y >= -0.5) & (y <= H - 0.5)
        inside[sel] = inside[sel] * in_img.to(torch.float32)
    # mip level, level-local coordinates, block offset and normalisation as one affine map
    row0 = (image_index * atlas.R).to(torch.float32)
    if atlas.levels > 0:
        lvl = torch.round(torch.log2(s.clamp_min(1e-6))).clamp(0, atlas.levels).long()
        f = torch.pow(2.0, lvl.to(torch.float32))
        wl = torch.as_tensor(atlas.widths, device=dev, dtype=torch.float32)[lvl]
        hl = torch.as_tensor(atlas.heights, device=dev, dtype=torch.float32)[lvl]
        off = torch.as_tensor(atlas.offsets, device=dev, dtype=torch.float32)[lvl] + row0
    else:
        f = torch.ones_like(s)
        wl = torch.full_like(s, float(W))
        hl = torch.full_like(s, float(H))
        off = row0
    ax = 2.0 / max(W - 1, 1)
    ay = 2.0 / max(atlas.B * atlas.R - 1, 1)
    scale = torch.stack([ax / f, ay / f], 1)                                  # (n,2)
    shift = torch.stack([(0.5 / f - 0.5) * ax - 1.0, (0.5 / f - 0.5 + off) * ay - 1.0], 1)
    a0n = a0 * scale + shift
    dun, dvn = du * scale, dv * scale
    lo = torch.stack([torch.full_like(s, -1.0), off * ay - 1.0], 1)
    hi = torch.stack([(wl - 1) * ax - 1.0, (hl - 1 + off) * ay - 1.0], 1)
    # grid = [j, i, 1] @ theta, one batched matrix product; clamp only where needed
    theta = torch.stack([dun, dvn, a0n], 1)                                   # (n,3,2)
    base = _grid_base(size, dev)
    grid = torch.matmul(base, theta).view(n, size, size, 2)
    corners = torch.matmul(base[[0, size - 1, size * (size - 1), size * size - 1]], theta)   # (n,4,2)
    clamp = ((corners < lo[:, None, :]) | (corners > hi[:, None, :])).flatten(1).any(1)
    if bool(clamp.any()):
        sel = torch.nonzero(clamp).squeeze(1)
        grid[sel] = torch.maximum(torch.minimum(grid[sel], hi[sel, None, None, :]), lo[sel, None, None, :])
    return grid, inside, s


_PYRAMIDS: dict = {}


def _pyramid(P: int, device) -> tuple:
    """Linear maps of :func:`fill_holes`'s push-pull on a P x P patch, built once per P by
    pushing the identity basis through ``avg_pool2d`` / ``interpolate``: ``down``
    (P*P, T) gives all coarser levels (2x2 means with ``ceil_mode``, P/2 ... 1x1, T
    cells in all) in one matrix product; ``ups[l]`` (cells of level l+1, cells of
    level l) is the bilinear upsampling from level l+1 to level l (level 0 = P x P);
    ``spans[l]`` the columns of level l (l >= 1) in ``down``'s output."""
    key = (int(P), str(device))
    if key not in _PYRAMIDS:
        with torch.no_grad():
            eye = torch.eye(P * P, dtype=torch.float64).reshape(P * P, 1, P, P)
            levels, t = [eye], eye
            while t.shape[-1] > 1 or t.shape[-2] > 1:
                t = F.avg_pool2d(t, 2, ceil_mode=True)
                levels.append(t)
            down = torch.cat([lv.reshape(P * P, -1) for lv in levels[1:]], 1)
            spans, o = [None], 0
            for lv in levels[1:]:
                c = lv.shape[-1] * lv.shape[-2]
                spans.append((o, o + c))
                o += c
            ups = []
            for fine, coarse in zip(levels[:-1], levels[1:]):
                hc, wc = coarse.shape[-2:]
                basis = torch.eye(hc * wc, dtype=torch.float64).reshape(hc * wc, 1, hc, wc)
                up = F.interpolate(basis, size=fine.shape[-2:], mode="bilinear", align_corners=False)
                ups.append(up.reshape(hc * wc, -1).to(device=device, dtype=torch.float32))
        _PYRAMIDS[key] = (down.to(device=device, dtype=torch.float32), ups, spans)
    return _PYRAMIDS[key]


def _pyramid_from1(P: int, device) -> torch.Tensor:
    """``down`` of :func:`_pyramid` expressed on level 1 ((P/2)^2 rows; P even): level 1
    is the identity, the coarser levels the 2x2 means of the level above."""
    key = ("from1", int(P), str(device))
    if key not in _PYRAMIDS:
        h = P // 2
        eye = torch.eye(h * h, dtype=torch.float64).reshape(h * h, 1, h, h)
        levels, t = [eye], eye
        while t.shape[-1] > 1 or t.shape[-2] > 1:
            t = F.avg_pool2d(t, 2, ceil_mode=True)
            levels.append(t)
        _PYRAMIDS[key] = torch.cat([lv.reshape(h * h, -1) for lv in levels], 1).to(device=device,
                                                                                   dtype=torch.float32)
    return _PYRAMIDS[key]


def _fill_push_pull(dm: torch.Tensor) -> torch.Tensor:
    """Push-pull of :func:`fill_holes` for ``dm`` (n,2,P,P) = [d * m, m] with binary m,
    as a few matrix products (:func:`_pyramid`): returns the level-0 upsampling
    ``up`` (n,P,P) of the filled coarser level; the filled patch is
    ``where(m, d, up)``. Coarser levels: known cells (weight > 1e-6) keep their
    masked mean, the others take the upsampled coarser level, as in fill_holes."""
    n, _, P, _ = dm.shape
    down, ups, spans = _pyramid(P, dm.device)
    if P == 1:
        return torch.zeros((n, 1, 1), device=dm.device)
    if P % 2 == 0 and P >= 4:                                          # level 1 by 2x2 sums (cheaper than
        c = _pyramid_from1(P, dm.device)                                 # the P*P-row product), then the rest
        l1 = dm[..., 0::2, 0::2] + dm[..., 0::2, 1::2]
        l1.add_(dm[..., 1::2, 0::2]).add_(dm[..., 1::2, 1::2]).mul_(0.25)
        pyr = (l1.reshape(2 * n, -1) @ c).view(n, 2, -1)
    else:
        pyr = (dm.reshape(2 * n, P * P) @ down).view(n, 2, -1)          # all levels, means of d*m and m
    w = pyr[:, 1]
    unknown = (w <= 1e-6).to(torch.float32)
    ratio = pyr[:, 0] / w.clamp_min(1e-12)                              # 0 in unknown cells (d*m = 0 there)
    L = len(spans) - 1
    lo, hi = spans[L]
    filled = ratio[:, lo:hi]                                            # 1x1: patch mean (0 if empty)
    for lvl in range(L - 1, 0, -1):
        lo, hi = spans[lvl]
        up = filled @ ups[lvl]
        filled = torch.addcmul(ratio[:, lo:hi], up, unknown[:, lo:hi])   # where(known, ratio, up)
    return (filled @ ups[0]).view(n, P, P)


def _extract(atlas: _Atlas, has_o3d, rects, image_index, cfg: FeatureConfig, x_out: torch.Tensor):
    """Lenz steps 2-6 for one chunk of rectangles, written into ``x_out`` (n,7,S,S).

    Returns the depth mask ``md`` and the colour (inside) mask ``mc``, (n,S,S) each, soft
    when ``cfg.oversample > 1``. Same computation as :func:`remove_depth_outliers`,
    :func:`fill_holes` and :func:`patch_normals` on the sampled crop, rearranged into
    few, large, mostly in-place tensor ops on preallocated buffers.
    """
    if cfg.preset == "lenz":                               # Lenz's own steps (bnsae.lenz)
        from .lenz import extract_lenz
        return extract_lenz(atlas.level0, rects, image_index, cfg, x_out)
    S = cfg.size
    k = max(int(cfg.oversample), 1)
    P = S * k
    n = rects.shape[0]
    grid, inside, s = _fast_grid(atlas, rects, image_index, P)
    crops = F.grid_sample(atlas.tensor, grid.view(1, n * P, P, 2), mode="bilinear", padding_mode="border",
                          align_corners=True)[0].view(atlas.C, n, P, P)
    xb = x_out if k == 1 else x_out.new_empty((n, 7, P, P))

    # step 3: depth d = crop(d*valid)/crop(valid) where valid > 0.5 and inside; 0 elsewhere
    dm = crops.new_empty((n, 2, P, P))                   # [d * m, m]: push-pull's level 0
    d, mf = dm[:, 0], dm[:, 1]
    valid = crops[1]
    torch.gt(valid, 0.5, out=mf)
    mf.mul_(inside)
    valid.clamp_(min=0.5)                                # where valid <= 0.5 the sample is masked
    torch.div(crops[0], valid, out=d)
    d.mul_(mf)
    # outlier removal: d is kept centred and zero outside the mask, so the masked
    # sums are plain sums (one reduction each)
    d2, m2 = d.reshape(n, P * P), mf.reshape(n, P * P)   # views
    cnt = m2.sum(1).clamp_min_(1.0)
    d2.sub_((d2.sum(1) / cnt)[:, None]).mul_(m2)
    sigma = float(cfg.outlier_sigma)
    keep = None
    for _ in range(int(cfg.outlier_passes)):
        thr = torch.linalg.vector_norm(d2, dim=1).div_(cnt.sqrt()).mul_(sigma)
        keep = torch.abs(d2, out=keep)                   # comparisons straight into float32 (no bool
        torch.le(keep, thr[:, None], out=keep)           # tensor and cast: ~3x cheaper on CPU)
        m2.mul_(keep)
        d2.mul_(keep)
        cnt = m2.sum(1).clamp_min_(1.0)
        d2.sub_((d2.sum(1) / cnt)[:, None]).mul_(m2)
    # hole filling (push-pull): known pixels keep d, holes take the coarser level
    up = _fill_push_pull(dm)
    z = xb[:, 0]
    torch.addcmul(d, up, 1.0 - mf, out=z)                # d + up * (1 - m), m binary, d = 0 in holes

    # step 4: normals (MATLAB gradient: central differences, one-sided at the edges),
    # mm of depth per image pixel, n = (-dz/dx, -dz/dy, 1) / |.|, written into x channels 4-6
    nx, ny, nz = xb[:, 4], xb[:, 5], xb[:, 6]
    if P >= 2:
        torch.sub(z[:, :, 2:], z[:, :, :-2], out=nx[:, :, 1:-1])
        torch.sub(z[:, :, 1:2], z[:, :, 0:1], out=nx[:, :, 0:1])
        torch.sub(z[:, :, -1:], z[:, :, -2:-1], out=nx[:, :, -1:])
        nx[:, :, ::P - 1].mul_(2.0)
        torch.sub(z[:, 2:], z[:, :-2], out=ny[:, 1:-1])
        torch.sub(z[:, 1:2], z[:, 0:1], out=ny[:, 0:1])
        torch.sub(z[:, -1:], z[:, -2:-1], out=ny[:, -1:])
        ny[:, ::P - 1].mul_(2.0)
        hf = (-500.0 / s)[:, None, None]                 # -1000 mm/m * 0.5 (central) / (image px per crop px)
        nx.mul_(hf)
        ny.mul_(hf)
    else:
        nx.zero_()
        ny.zero_()
    torch.mul(nx, nx, out=nz)
    nz.addcmul_(ny, ny).add_(1.0).rsqrt_()
    nx.mul_(nz)
    ny.mul_(nz)
    if atlas.C > 5:                           # Open3D normals: rotate into the crop frame
        _, ex, ey, _, _ = _rect_frames(rects)
        n3 = crops[5:8]
        ncx = n3[0] * ex[:, 0, None, None] + n3[1] * ex[:, 1, None, None]
        ncy = n3[0] * ey[:, 0, None, None] + n3[1] * ey[:, 1, None, None]
        ncz = n3[2]
        inv = torch.rsqrt((ncx * ncx + ncy * ncy + ncz * ncz).clamp_min(1e-12))
        nc = torch.stack([ncx * inv, ncy * inv, ncz * inv], dim=1)
        use = has_o3d[image_index][:, None, None, None]
        xb[:, 4:7] = torch.where(use, nc, xb[:, 4:7])

    # step 5 colour; everything zero outside the rectangle / image
    torch.mul(crops[2:5].transpose(0, 1), inside[:, None], out=xb[:, 1:4])
    z.mul_(inside)
    xb[:, 4:7].mul_(inside[:, None])
    if k == 1:
        return mf, inside
    x_out.copy_(F.avg_pool2d(xb, k))
    md = F.avg_pool2d(mf[:, None], k)[:, 0].clamp_(0, 1)
    mc = F.avg_pool2d(inside[:, None], k)[:, 0].clamp_(0, 1)
    return md, mc


def _write_mask(mask: torch.Tensor, md: torch.Tensor, mc: torch.Tensor) -> None:
    """The 7-channel mask: depth mask for D, Nx, Ny, Nz, colour mask for Y, U, V."""
    mask[:, 0] = md
    mask[:, 1:4] = mc[:, None]
    mask[:, 4:7] = md[:, None]


def raw_rectangle_features(rgb, depth, rects, image_index, cfg: FeatureConfig | None = None,
                           points=None, device=None, chunk: int = 1024) -> RawFeatures:
    """Lenz steps 1-6 for all rectangles of a batch of images.

    ``rgb`` (B,H,W,3) uint8, ``depth`` (B,H,W) metres (0 = no data), tensors or
    arrays (a single image without the batch axis is accepted); ``rects`` (N,4,2);
    ``image_index`` (N,); ``points`` None, or per image (H,W,3) metres / None,
    used when ``cfg.normals == "open3d"``. Per-image work (YUV, table surface,
    Open3D normals) is done once; rectangles are processed ``chunk`` at a time,
    each chunk in one batched pass. Returns :class:`RawFeatures` on ``device``.
    """
    cfg = _default_cfg(cfg)
    device = _dev(device)
    rects = torch.as_tensor(np.asarray(rects, dtype=np.float32) if not torch.is_tensor(rects) else rects)
    rects = rects.to(device=device, dtype=torch.float32).reshape(-1, 4, 2)
    image_index = torch.as_tensor(image_index).to(device=device, dtype=torch.long).reshape(-1)
    if image_index.numel() != rects.shape[0]:
        raise ValueError(f"image_index has {image_index.numel()} entries for {rects.shape[0]} rectangles")
    if torch.isnan(rects).any():
        raise ValueError("rectangles with NaN vertices must be dropped before feature extraction (Lenz step 2)")
    with torch.no_grad(), _feature_threads() as workers:
        atlas, has_o3d = _image_channels(rgb, depth, cfg, points, device)
        if image_index.numel() and (image_index.min() < 0 or image_index.max() >= atlas.B):
            raise ValueError("image_index out of range")
        out = _raw_from_atlas(atlas, has_o3d, rects, image_index, cfg, chunk, workers)
        _give_buffer(atlas.blocks)
    return out


def _raw_from_atlas(atlas, has_o3d, rects: torch.Tensor, image_index: torch.Tensor, cfg: FeatureConfig,
                    chunk: int, workers: int) -> RawFeatures:
    """Steps 2-6 of ``rects`` (on ``image_index`` of the prepared ``atlas``) -> :class:`RawFeatures`."""
    S = cfg.size
    x = torch.empty((rects.shape[0], 7, S, S), device=rects.device)
    mask = torch.empty_like(x)

    def consume(i0, i1, xc, md, mc):
        _write_mask(mask[i0:i1], md, mc)

    _run_chunks(atlas, has_o3d, rects, image_index, cfg, chunk, consume, x, workers)
    return RawFeatures(x, mask)


@contextmanager
def _feature_threads():
    """Run the feature code with one intra-op thread in the calling thread; yields the
    caller's ``torch.get_num_threads()``, used as the number of chunk workers
    (:func:`_run_chunks`). The caller's setting is restored afterwards."""
    prev = torch.get_num_threads()
    if prev > 1:
        torch.set_num_threads(1)
    try:
        yield prev
    finally:
        if prev > 1 or torch.get_num_threads() != prev:
            torch.set_num_threads(prev)


_ATLAS_CACHE: dict = {}
_ATLAS_LOCK = threading.Lock()


def _digest(a) -> str:
    if torch.is_tensor(a):
        a = a.detach().cpu().numpy()
    a = np.ascontiguousarray(a)
    return f"{a.shape}{a.dtype}" + hashlib.sha1(memoryview(a).cast("B")).hexdigest()


def _image_atlas_cached(rgb, depth, cfg: FeatureConfig, points, device):
    """:func:`_image_channels` of one image, reusing the last result when the image
    content (SHA-1 of the rgb and depth bytes), ``cfg`` and device are the same
    (one entry; not used with point clouds)."""
    if points is not None:
        return _image_channels(rgb, depth, cfg, [points], device)
    key = (_digest(rgb), _digest(depth), json.dumps(config.as_dict(cfg), sort_keys=True, default=str), str(device))
    with _ATLAS_LOCK:
        hit = _ATLAS_CACHE.get("last")
        if hit is not None and hit[0] == key:
            return hit[1]
    res = _image_channels(rgb, depth, cfg, None, device)
    with _ATLAS_LOCK:
        _ATLAS_CACHE["last"] = (key, res)
    return res


_POOL = None
_POOL_LOCK = threading.Lock()
_LOCAL = threading.local()


def _init_worker() -> None:
    # each worker runs its chunks with one intra-op thread (OpenMP and MKL settings are
    # per thread); torch.set_num_threads also sets the process default, which
    # _run_chunks restores in the calling thread afterwards
    torch.get_num_threads()
    torch.set_num_threads(1)


def _worker_pool(workers: int) -> ThreadPoolExecutor:
    """The module's worker threads (recreated after a fork: threads do not survive it)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None or _POOL[0] != os.getpid() or _POOL[1]._max_workers < workers:
            _POOL = (os.getpid(), ThreadPoolExecutor(max_workers=workers, thread_name_prefix="bnsae-features",
                                                     initializer=_init_worker))
        return _POOL[1]


def _workers(n_chunks: int, workers: int) -> int:
    """Worker threads for ``n_chunks`` chunks: ``workers`` (the caller's
    ``torch.get_num_threads()``; ``BNSAE_FEATURE_WORKERS`` overrides), at most one per chunk."""
    env = os.environ.get("BNSAE_FEATURE_WORKERS")
    w = int(env) if env else int(workers)
    return max(1, min(w, n_chunks))


def _run_chunks(atlas, has_o3d, rects, image_index, cfg, chunk, consume, x_out=None, workers: int = 1):
    """Steps 2-6 for ``rects`` ``chunk`` at a time: each chunk's features go to
    ``x_out[i0:i1]`` (or a per-thread scratch buffer when ``x_out`` is None), then
    ``consume(i0, i1, x_chunk, md, mc)`` is called (it writes disjoint rows).

    Threads: with ``torch.get_num_threads() > 1`` and several chunks, chunks run in
    parallel on a pool of that many worker threads, each with one intra-op thread
    (chunk-level parallelism). Measured on the 2-core development machine this is
    faster than torch's own intra-op threading of the same ops (most ops here are
    small, and ``grid_sample`` parallelises only over its batch of 1), and it
    degrades gracefully when other processes load the cores, whereas 2 OpenMP
    threads on a busy 2-core machine were 2-4x *slower* than 1 thread. Call with
    ``torch.set_num_threads(1)`` (or ``BNSAE_FEATURE_WORKERS=1``) for a single thread.
    """
    N = rects.shape[0]
    chunk = max(int(chunk), 1)
    S = cfg.size
    dev = atlas.tensor.device
    spans = [(i0, min(N, i0 + chunk)) for i0 in range(0, N, chunk)]

    def run(span):
        i0, i1 = span
        if x_out is not None:
            xc = x_out[i0:i1]
        else:
            buf = getattr(_LOCAL, "scratch", None)
            if buf is None or buf.shape[0] < i1 - i0 or buf.device != dev or buf.shape[-1] != S:
                buf = _LOCAL.scratch = torch.empty((i1 - i0, 7, S, S), device=dev)
            xc = buf[:i1 - i0]
        with torch.no_grad():
            md, mc = _extract(atlas, has_o3d, rects[i0:i1], image_index[i0:i1], cfg, xc)
            consume(i0, i1, xc, md, mc)

    nw = _workers(len(spans), workers) if dev.type == "cpu" else 1
    if nw <= 1:
        for sp in spans:
            run(sp)
    else:
        list(_worker_pool(nw).map(run, spans))


# =========================================================================== steps 7, 9
def binarize(mask, cfg: FeatureConfig | None = None):
    """Masks binarised at ``> cfg.mask_threshold`` (0.75, Lenz step 7), as float32."""
    thr = _default_cfg(cfg).mask_threshold
    return (mask > thr).to(torch.float32) if torch.is_tensor(mask) else (np.asarray(mask) > thr).astype(np.float32)


def casewise_depth_whiten(x, mask, cfg: FeatureConfig | None = None):
    """Lenz step 7, per rectangle: depth block minus its masked mean, divided by
    max(masked std, ``cfg.depth_std_floor_m`` = 10 mm); mask binarised at > 0.75.
    ``x``, ``mask`` (N,4032), numpy or torch; returns a new array of the same
    kind, other channels unchanged."""
    cfg = _default_cfg(cfg)
    sl = channel_slice("D")
    m = binarize(mask[:, sl], cfg)
    if torch.is_tensor(x):
        out = x.to(torch.float32).clone()
        d = out[:, sl]
        m = m.to(d.device)
        n = m.sum(1, keepdim=True).clamp_min(1.0)
        d = d - (d * m).sum(1, keepdim=True) / n
        std = ((d * d * m).sum(1, keepdim=True) / n).sqrt().clamp_min(cfg.depth_std_floor_m)
    else:
        out = np.array(x, dtype=np.float32, copy=True)
        d = out[:, sl]
        n = np.maximum(m.sum(1, keepdims=True), 1.0)
        d = d - (d * m).sum(1, keepdims=True) / n
        std = np.maximum(np.sqrt((d * d * m).sum(1, keepdims=True) / n), cfg.depth_std_floor_m)
    out[:, sl] = d / std
    return out


def scaled_mask(mask, cfg: FeatureConfig | None = None):
    """Lenz step 9: per rectangle and channel, binarised mask / max(visible fraction, 0.6).

    ``mask`` (N, 7*S*S) numpy or torch; returns float32 of the same kind."""
    cfg = _default_cfg(cfg)
    m = binarize(mask, cfg)
    n = m.shape[0]
    blocks = m.reshape(n, len(CHANNELS), -1)
    frac = blocks.mean(-1, keepdims=True) if not torch.is_tensor(m) else blocks.mean(-1, keepdim=True)
    frac = frac.clamp_min(cfg.min_visible) if torch.is_tensor(m) else np.maximum(frac, cfg.min_visible)
    return (blocks / frac).reshape(n, -1)


def network_input(x_white, mask, cfg: FeatureConfig | None = None):
    """Lenz step 9: whitened data times :func:`scaled_mask` of the (soft or binary) mask."""
    return x_white * scaled_mask(mask, cfg)


class FeatureWhitener:
    """Training-set whitening (Lenz step 7), fitted on training data only.

    ``fit(x, mask)`` learns ``mean_`` (4032,), the masked mean of every entry
    over the training set, and ``scale_`` (7,), the masked std of each channel
    block after centring. ``transform(x, mask)`` gives ``(x - mean_) / scale_``
    with entries whose mask is <= ``mask_threshold`` set to 0. Inputs numpy or
    torch (output of the same kind). Saved with a model via ``save``/``load``.
    """

    def __init__(self, mask_threshold: float = 0.75, channels: int = len(CHANNELS), min_scale: float = 1e-6):
        self.mask_threshold = float(mask_threshold)
        self.channels = int(channels)
        self.min_scale = float(min_scale)
        self.mean_: np.ndarray | None = None
        self.scale_: np.ndarray | None = None

    def _bin(self, mask):
        return (np.asarray(mask) > self.mask_threshold).astype(np.float64)

    def fit(self, x, mask) -> "FeatureWhitener":
        x = np.asarray(x.cpu() if torch.is_tensor(x) else x, dtype=np.float64)
        m = self._bin(mask.cpu() if torch.is_tensor(mask) else mask)
        cnt = m.sum(0)
        self.mean_ = ((x * m).sum(0) / np.maximum(cnt, 1.0)).astype(np.float32)
        c = (x - self.mean_) * m
        n, d = x.shape
        c2 = (c * c).reshape(n, self.channels, -1).sum((0, 2))
        k = m.reshape(n, self.channels, -1).sum((0, 2))
        self.scale_ = np.maximum(np.sqrt(c2 / np.maximum(k, 1.0)), self.min_scale).astype(np.float32)
        return self

    def _check(self):
        if self.mean_ is None:
            raise RuntimeError("FeatureWhitener is not fitted; call fit(x_train, mask_train) first")

    def transform(self, x, mask):
        self._check()
        block = self.mean_.shape[0] // self.channels
        if torch.is_tensor(x):
            mean = torch.as_tensor(self.mean_, device=x.device)
            scale = torch.as_tensor(np.repeat(self.scale_, block), device=x.device)
            mb = (torch.as_tensor(mask, device=x.device) > self.mask_threshold).to(torch.float32)
            return ((x.to(torch.float32) - mean) / scale) * mb
        x = np.asarray(x, dtype=np.float32)
        mb = (np.asarray(mask) > self.mask_threshold).astype(np.float32)
        return ((x - self.mean_) / np.repeat(self.scale_, block)) * mb

    def fit_transform(self, x, mask):
        return self.fit(x, mask).transform(x, mask)

    def state_dict(self) -> dict:
        self._check()
        return {"mean_": self.mean_.copy(), "scale_": self.scale_.copy(),
                "mask_threshold": self.mask_threshold, "channels": self.channels, "min_scale": self.min_scale}

    @classmethod
    def from_state_dict(cls, state: dict) -> "FeatureWhitener":
        w = cls(mask_threshold=float(state["mask_threshold"]), channels=int(state["channels"]),
                min_scale=float(state.get("min_scale", 1e-6)))
        w.mean_ = np.asarray(state["mean_"], dtype=np.float32)
        w.scale_ = np.asarray(state["scale_"], dtype=np.float32)
        return w

    def save(self, path) -> None:
        """Write an ``.npz`` (atomically) holding :meth:`state_dict`."""
        from .cache import atomic_path
        st = self.state_dict()
        with atomic_path(Path(path)) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **{k: np.asarray(v) for k, v in st.items()})

    @classmethod
    def load(cls, path) -> "FeatureWhitener":
        with np.load(path) as z:
            return cls.from_state_dict({k: z[k] for k in z.files})

    def __repr__(self) -> str:
        fitted = "fitted" if self.mean_ is not None else "unfitted"
        return f"FeatureWhitener(mask_threshold={self.mask_threshold}, {fitted})"


# =========================================================================== dataset level
@dataclass
class FeatureSet:
    """Features of a dataset's rectangles: ``x`` (N,4032) float32 after case-wise depth
    whitening, before training-set whitening; ``mask`` (N,4032) soft; labels ``y``
    (1 graspable); provenance arrays; ``skipped``: images without (usable) depth,
    which have no rows here (never dropped silently)."""
    x: np.ndarray
    mask: np.ndarray
    y: np.ndarray
    image_ids: np.ndarray
    object_ids: np.ndarray
    rect_index: np.ndarray
    rects: np.ndarray
    skipped: int = 0
    skipped_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __len__(self) -> int:
        return int(self.x.shape[0])

    def subset(self, idx) -> "FeatureSet":
        idx = np.asarray(idx)
        return FeatureSet(self.x[idx], self.mask[idx], self.y[idx], self.image_ids[idx],
                          self.object_ids[idx], self.rect_index[idx], self.rects[idx],
                          self.skipped, self.skipped_ids)

    def _save(self, path) -> None:
        with open(path, "wb") as fh:
            np.savez(fh, **{f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)})

    @classmethod
    def _load(cls, path) -> "FeatureSet":
        with np.load(path) as z:
            kw = {f.name: z[f.name] for f in dataclasses.fields(cls)}
        kw["skipped"] = int(kw["skipped"])
        return cls(**kw)


def _images_features(ds, chunk, cfg: FeatureConfig, device, raw_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Steps 1-7 (to case-wise depth whitening; 1-6 with ``raw_only``) for ``chunk`` =
    [(record, depth, rects (K,4,2))] in one batched pass (``raw_only``: no whitening): ``(x, mask)`` numpy (sum K, 4032)
    in chunk order."""
    rgbs = [ds.load_rgb(rec) for rec, _, _ in chunk]
    pts = [ds.load_points(rec) if cfg.normals == "open3d" else None for rec, _, _ in chunk]
    rects = np.concatenate([r for _, _, r in chunk]).astype(np.float32)
    idx = np.concatenate([np.full(len(r), b) for b, (_, _, r) in enumerate(chunk)])
    raw = raw_rectangle_features(np.stack(rgbs), np.stack([d for _, d, _ in chunk]), rects, idx, cfg,
                                 points=pts, device=device)
    x, m = raw.flat()
    if not raw_only:
        x = casewise_depth_whiten(x, m, cfg)
    return x.cpu().numpy(), m.cpu().numpy()


def _compute_dataset(ds, cfg: FeatureConfig, device, progress: bool, chunk_images: int,
                     raw: bool = False) -> FeatureSet:
    df = ds.rectangles()
    all_rects = ds.all_rects().astype(np.float32)
    starts = {}
    ids = df["image_id"].to_numpy()
    for i, iid in enumerate(ids):
        starts.setdefault(int(iid), []).append(i)
    recs = [r for r in ds.records if int(r.image_id) in starts]
    xs, ms, rows, skipped = [], [], [], []
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(recs), desc="features", unit="img")
    for c0 in range(0, len(recs), chunk_images):
        chunk = []
        for rec in recs[c0:c0 + chunk_images]:
            if not rec.has_depth or (cfg.depth_source == "z" and rec.pcd_path is None):
                skipped.append(rec.image_id)
                continue
            depth = ds.load_depth(rec, source=cfg.depth_source)
            if depth is None:
                skipped.append(rec.image_id)
                continue
            sel = starts[int(rec.image_id)]
            chunk.append((rec, depth, all_rects[sel]))
            rows.extend(sel)
        if chunk:
            x, m = _images_features(ds, chunk, cfg, device, raw_only=raw)
            xs.append(x)
            ms.append(m)
        if bar is not None:
            bar.update(min(chunk_images, len(recs) - c0))
    if bar is not None:
        bar.close()
    rows = np.asarray(rows, dtype=np.int64)
    D = len(CHANNELS) * cfg.size * cfg.size
    sub = df.iloc[rows]
    return FeatureSet(
        x=np.concatenate(xs) if xs else np.zeros((0, D), np.float32),
        mask=np.concatenate(ms) if ms else np.zeros((0, D), np.float32),
        y=sub["label"].to_numpy().astype(np.int64),
        image_ids=sub["image_id"].to_numpy().astype(np.int64),
        object_ids=sub["object_id"].fillna(-1).to_numpy().astype(np.int64),
        rect_index=sub["rect_index"].to_numpy().astype(np.int64),
        rects=all_rects[rows] if len(rows) else np.zeros((0, 4, 2), np.float32),
        skipped=len(skipped), skipped_ids=np.asarray(skipped, dtype=np.int64))


def dataset_features(ds, cfg: FeatureConfig | None = None, device=None, cache: bool = True,
                     progress: bool = True, chunk_images: int = 4, raw: bool = False) -> FeatureSet:
    """Features of every usable rectangle of a :class:`~bnsae.data.cornell.CornellDataset`
    (Lenz steps 1-7, up to the case-wise depth whitening), in ``ds.rectangles()`` order.

    Images are loaded ``chunk_images`` at a time, each chunk in one batched pass.
    Images without depth are skipped and counted in ``FeatureSet.skipped``.
    Cached under ``cache_dir()/features`` keyed by the dataset root, a
    fingerprint of its files (names, sizes, mtimes), the image ids and ``cfg``
    (its ``preset`` included). ``raw``: steps 1-6 only (depth not case-wise whitened),
    as ``python -m bnsae features --raw`` writes them.
    """
    cfg = _default_cfg(cfg)
    device = _dev(device)
    if not cache:
        return _compute_dataset(ds, cfg, device, progress, chunk_images, raw)
    from .cache import cached
    root = Path(ds.root).resolve()
    ids = ",".join(str(int(r.image_id)) for r in ds.records)
    key = {"root": str(root), "fingerprint": root_fingerprint(root),
           "images": hashlib.sha256(ids.encode()).hexdigest()[:16],
           "cfg": config.as_dict(cfg), "version": FEATURE_VERSION}
    if raw:
        key["raw"] = True
    return cached("features", key, "npz",
                  build=lambda: _compute_dataset(ds, cfg, device, progress, chunk_images, raw),
                  save=lambda fs, tmp: fs._save(tmp), load=FeatureSet._load)


def prepare_inputs(train: FeatureSet, test: FeatureSet | None, cfg: FeatureConfig | None = None):
    """Fit a :class:`FeatureWhitener` on ``train`` only and build network inputs (steps 7, 9).

    Returns ``(x_train, mask_train, x_test, mask_test, whitener)``: ``x`` = whitened
    data * scaled mask (N,4032) float32; ``mask`` = the scaled mask
    (binarised at 0.75, divided by max(visible fraction, 0.6)); test entries None
    when ``test`` is None.
    """
    cfg = _default_cfg(cfg)
    w = FeatureWhitener(mask_threshold=cfg.mask_threshold).fit(train.x, train.mask)

    def build(fs):
        sm = scaled_mask(fs.mask, cfg).astype(np.float32)
        return (w.transform(fs.x, fs.mask) * sm).astype(np.float32), sm

    xtr, mtr = build(train)
    xte, mte = build(test) if test is not None else (None, None)
    return xtr, mtr, xte, mte, w


class _FusedInput:
    """Steps 7 and 9 for one chunk of raw features, fused into a few in-place ops: the
    case-wise depth whitening, the training-set whitening of ``whitener`` and the mask
    rescaling, numerically ``network_input(whitener.transform(casewise_depth_whiten(x, m),
    m), m)``. ``__call__(xc, md, mc, o)`` writes the network input of ``xc`` (n,7,S,S) with
    depth mask ``md`` and colour mask ``mc`` (n,S,S) into ``o`` (n,4032)."""

    def __init__(self, whitener: "FeatureWhitener", cfg: FeatureConfig, device):
        whitener._check()
        PP = cfg.size * cfg.size
        self.PP = PP
        self.wmean = torch.as_tensor(whitener.mean_, dtype=torch.float32, device=device).view(len(CHANNELS), PP)
        self.wscale = torch.as_tensor(whitener.scale_, dtype=torch.float32, device=device)
        self.thr, self.wthr = float(cfg.mask_threshold), float(whitener.mask_threshold)
        self.floor, self.min_vis = float(cfg.depth_std_floor_m), float(cfg.min_visible)

    def __call__(self, xc, md, mc, out):
        n, PP, thr, wthr, wmean = xc.shape[0], self.PP, self.thr, self.wthr, self.wmean
        xf = xc.view(n, 7, PP)
        o = out.view(n, 7, PP)
        bD = torch.gt(md.reshape(n, PP), thr, out=md.new_empty((n, PP)))   # binarised masks (step 7),
        bC = torch.gt(mc.reshape(n, PP), thr, out=mc.new_empty((n, PP)))   # compared straight into float32
        cD, cC = bD.sum(1), bC.sum(1)
        # case-wise depth whitening: minus masked mean, / max(masked std, floor)
        d, od = xf[:, 0], o[:, 0]
        nD = cD.clamp_min(1.0)
        torch.sub(d, (torch.linalg.vecdot(d, bD) / nD)[:, None], out=od)
        std = (torch.linalg.vecdot(od * bD, od) / nD).sqrt_().clamp_min_(self.floor)
        od.div_(std[:, None])
        # training-set whitening and mask rescaling (step 9): (x - mean) / scale * mask / frac
        od.sub_(wmean[0])
        torch.sub(xf[:, 1:], wmean[1:], out=o[:, 1:])
        gD = bD if wthr == thr else bD * (md.reshape(n, PP) > wthr)
        gC = bC if wthr == thr else bC * (mc.reshape(n, PP) > wthr)
        fD = (cD / PP).clamp_min_(self.min_vis)
        fC = (cC / PP).clamp_min_(self.min_vis)
        frac = torch.stack([fD, fC, fC, fC, fD, fD, fD], 1)
        coef = 1.0 / (frac * self.wscale)                              # (n,7)
        od.mul_(gD).mul_(coef[:, 0:1])
        o[:, 1:4].mul_(gC[:, None]).mul_(coef[:, 1:4, None])
        o[:, 4:7].mul_(gD[:, None]).mul_(coef[:, 4:7, None])


def image_rectangle_features(rgb, depth, rects, whitener: FeatureWhitener, cfg: FeatureConfig | None = None,
                             device=None, points=None, chunk: int = 1024, out: torch.Tensor | None = None) -> torch.Tensor:
    """Network input (N,4032) float32 torch tensor on ``device`` for many rectangles of one
    image (steps 1-9, training statistics from ``whitener``), e.g. detection candidates.

    Per-image work (YUV, mip levels) is done once and kept for the next call with the
    same image content (detection scores its candidates in batches); rectangles run
    ``chunk`` at a time, in parallel over ``torch.get_num_threads()`` worker threads
    (see :func:`_run_chunks`). Numerically the composition
    ``network_input(whitener.transform(casewise_depth_whiten(x, m), m), m)`` of the
    raw features, fused into a few in-place ops per chunk (:class:`_FusedInput`). ``out``:
    write into this (N,4032) tensor instead of a new one (the search reuses one buffer for
    all its batches: fresh pages cost more than the whitening that fills them)."""
    cfg = _default_cfg(cfg)
    device = _dev(device)
    rects = torch.as_tensor(np.asarray(rects, dtype=np.float32).reshape(-1, 4, 2), device=device)
    N, S = rects.shape[0], cfg.size
    shape = (N, len(CHANNELS) * S * S)
    if out is None:
        out = torch.empty(shape, device=device)
    elif tuple(out.shape) != shape or out.dtype != torch.float32 or out.device != torch.device(device) \
            or not out.is_contiguous():
        raise ValueError(f"out must be a contiguous float32 tensor of shape {shape} on {device}, "
                         f"not {out.dtype} {tuple(out.shape)} on {out.device}")
    if N == 0:
        return out
    fused = _FusedInput(whitener, cfg, device)
    index = torch.zeros(N, dtype=torch.long, device=device)

    def consume(i0, i1, xc, md, mc):
        fused(xc, md, mc, out[i0:i1])

    with _feature_threads() as workers:
        atlas, has_o3d = _image_atlas_cached(rgb, depth, cfg, points, device)
        _run_chunks(atlas, has_o3d, rects, index, cfg, chunk, consume, None, workers)
    return out


def image_symmetric_inputs(rgb, depth, rects, whitener: FeatureWhitener, cfg: FeatureConfig | None = None,
                           device=None, points=None) -> torch.Tensor:
    """Network inputs (4N,4032) of many rectangles of one image and of their patches'
    three symmetries, stacked as [patch; ``"mirror-cols"``; ``"mirror-rows"``;
    ``"half-turn"``] (:data:`PATCH_SYMMETRIES`) from one extraction of steps 1-6 (sharing
    :func:`image_rectangle_features`' one-image cache). Numerically
    ``network_input(whitener.transform(v, m_v), m_v)`` of each view ``v`` of
    :func:`transform_patch` applied to the case-wise whitened features (case-wise
    whitening commutes with the flips); used by the search's rerank."""
    cfg = _default_cfg(cfg)
    device = _dev(device)
    raw = image_raw_features(rgb, depth, rects, cfg, device, points=points)
    N, S = raw.x.shape[0], cfg.size
    out = torch.empty((4 * N, len(CHANNELS) * S * S), device=device)
    if N == 0:
        return out
    x, m = raw.flat()
    views = [(x, m)] + [transform_patch(x, m, kind, cfg) for kind in PATCH_SYMMETRIES]
    xs = torch.cat([v[0] for v in views]).view(4 * N, len(CHANNELS), S, S)
    ms = torch.cat([v[1] for v in views]).view(4 * N, len(CHANNELS), S, S)
    with torch.no_grad():
        _FusedInput(whitener, cfg, device)(xs, ms[:, 0], ms[:, 1], out)        # depth mask, colour mask
    return out


def image_raw_features(rgb, depth, rects, cfg: FeatureConfig | None = None, device=None, points=None,
                       chunk: int = 1024) -> RawFeatures:
    """:func:`raw_rectangle_features` (Lenz steps 1-6) for many rectangles of *one* image,
    sharing the per-image work (YUV, table surface, mip levels) with
    :func:`image_rectangle_features`' one-image cache: the search's rerank extracts its
    windows' raw features from the image it has just scored without redoing that work."""
    cfg = _default_cfg(cfg)
    device = _dev(device)
    rects = torch.as_tensor(np.asarray(rects, dtype=np.float32).reshape(-1, 4, 2), device=device)
    N = rects.shape[0]
    if N == 0:
        x = torch.empty((0, 7, cfg.size, cfg.size), device=device)
        return RawFeatures(x, torch.empty_like(x))
    with torch.no_grad(), _feature_threads() as workers:
        atlas, has_o3d = _image_atlas_cached(rgb, depth, cfg, points, device)
        return _raw_from_atlas(atlas, has_o3d, rects, torch.zeros(N, dtype=torch.long, device=device), cfg, chunk,
                               workers)


# --------------------------------------------------------------------------- other vertex orders
# Vertex orders of one physical rectangle and what each does to the patch in the crop
# frame of _rect_frames (a proper rotation, columns along p2->p1): swapping p1<->p2 (and
# p3<->p4) reverses ex and ey, a half turn; reversing the list keeps ex, ey and the
# origin, the same patch; both together: the half turn. (Before FEATURE_VERSION 4 the
# frame followed the winding and these orders gave mirror images.)
VERTEX_ORDERS = {"cols": (1, 0, 3, 2), "rows": (3, 2, 1, 0), "both": (2, 3, 0, 1)}
HALF_TURN = {"cols": True, "rows": False, "both": True}


def flip_features(x, mask, flip: str, cfg: FeatureConfig | None = None):
    """Features ``(N, 4032)`` of the same rectangles listed in vertex order
    :data:`VERTEX_ORDERS` ``[flip]``, computed from the features themselves: for
    ``"cols"`` and ``"both"`` the half turn (:func:`transform_patch` ``"half-turn"``), for
    ``"rows"`` the features unchanged (:data:`HALF_TURN`). Exact for the ``default``
    preset's crop frame on true rectangles (``tests/test_features.py`` checks it against
    re-extraction); the ``lenz`` preset rounds pixel positions, so there it holds up to a
    pixel. ``mask`` is turned alike."""
    if flip not in VERTEX_ORDERS:
        raise ValueError(f"flip must be one of {sorted(VERTEX_ORDERS)}, not {flip!r}")
    n = len(x)
    x = np.asarray(x, dtype=np.float32).reshape(n, -1)
    mask = np.asarray(mask, dtype=np.float32).reshape(n, -1)
    if not HALF_TURN[flip]:
        return x.copy(), mask.copy()
    return transform_patch(x, mask, "half-turn", cfg)


PATCH_SYMMETRIES = ("mirror-cols", "mirror-rows", "half-turn")
_SYMMETRY_AXES = {"mirror-cols": (-1,), "mirror-rows": (-2,), "half-turn": (-2, -1)}     # flipped patch axes
_SYMMETRY_NEGATES = {"mirror-cols": ("Nx",), "mirror-rows": ("Ny",), "half-turn": ("Nx", "Ny")}


def transform_patch(x, mask, kind: str, cfg: FeatureConfig | None = None):
    """Features ``(N, 4032)`` of the rectangles' patches mirrored or turned, computed from
    the features: ``"mirror-cols"`` mirrors the 24x24 blocks left-right and negates Nx,
    ``"mirror-rows"`` mirrors them top-bottom and negates Ny, ``"half-turn"`` does both (the
    same rectangle listed from the opposite corner, :data:`VERTEX_ORDERS` ``"cols"``). A mirror
    is the patch of the mirror-image scene: no vertex order of the rectangle gives it (the crop
    is a rotation), but the grasp is as good there. Numpy or torch in, the same kind out;
    commutes with case-wise depth whitening. ``mask`` is transformed alike. Used to augment
    positives (``bnsae.mining``) and to average the search's margins
    (:meth:`bnsae.detection.Evaluator.symmetric_margin`)."""
    if kind not in PATCH_SYMMETRIES:
        raise ValueError(f"kind must be one of {PATCH_SYMMETRIES}, not {kind!r}")
    S = _default_cfg(cfg).size
    axes, neg = _SYMMETRY_AXES[kind], _SYMMETRY_NEGATES[kind]
    sign = np.ones((len(CHANNELS), 1, 1), np.float32)
    for c in neg:
        sign[CHANNELS.index(c)] = -1.0
    if torch.is_tensor(x):
        n = x.shape[0]
        xb = x.reshape(n, len(CHANNELS), S, S)
        fx = torch.flip(xb, axes) * torch.as_tensor(sign, device=x.device)
        fm = torch.flip(torch.as_tensor(mask, device=x.device).reshape(xb.shape), axes)
        return fx.reshape(n, -1), fm.reshape(n, -1)
    xb = np.asarray(x, dtype=np.float32).reshape(-1, len(CHANNELS), S, S)
    n = xb.shape[0]
    fx = np.flip(xb, axes) * sign
    fm = np.flip(np.asarray(mask, dtype=np.float32).reshape(xb.shape), axes)
    return np.ascontiguousarray(fx).reshape(n, -1), np.ascontiguousarray(fm).reshape(n, -1)


def rectangles_features(ds, rects_by_image: dict, cfg: FeatureConfig | None = None, device=None,
                        chunk_images: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Lenz steps 1-7 (up to case-wise depth whitening) for arbitrary rectangles of some
    images of ``ds``: ``rects_by_image`` maps image id -> (K, 4, 2). Returns ``(x, mask)``
    (sum K, 4032) in the dict's order, as :func:`dataset_features` computes them for the
    labelled rectangles. Images without depth raise (the caller chose them)."""
    cfg = _default_cfg(cfg)
    device = _dev(device)
    D = len(CHANNELS) * cfg.size * cfg.size
    items = [(int(i), np.asarray(r, dtype=np.float32).reshape(-1, 4, 2)) for i, r in rects_by_image.items()]
    items = [(i, r) for i, r in items if len(r)]
    xs, ms = [], []
    for c0 in range(0, len(items), chunk_images):
        chunk = []
        for iid, r in items[c0:c0 + chunk_images]:
            rec = ds.record(iid)
            depth = ds.load_depth(rec, source=cfg.depth_source)
            if depth is None:
                raise ValueError(f"{rec.name}: no depth, cannot compute rectangle features")
            chunk.append((rec, depth, r))
        x, m = _images_features(ds, chunk, cfg, device)
        xs.append(x)
        ms.append(m)
    if not xs:
        return np.zeros((0, D), np.float32), np.zeros((0, D), np.float32)
    return np.concatenate(xs), np.concatenate(ms)
