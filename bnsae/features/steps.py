"""Lenz's steps 1-6 of the ``default`` preset, one function each (docs/method.md s.3).

:func:`image_channels` does the per-image work once (steps 1, 5 and the step-6 prefilter);
:func:`extract_chunk` then runs steps 2-6 on a chunk of rectangles by calling, in order,
:func:`~bnsae.features.geometry.crop_grid` / :func:`~bnsae.features.geometry.sample` (step 2),
:func:`masked_depth`, :func:`remove_depth_outliers`, :func:`fill_holes` (step 3),
:func:`patch_normals` (step 4), :func:`colour` (step 5) and :func:`area_average` (step 6).
The steps work in place on preallocated float32 chunks (few, large tensor operations; no
per-rectangle Python loop); the slow per-rectangle readable versions they are tested against
are in ``tests/feature_oracles.py``. Why each step is done this way, and what it cost or
saved: docs/features.md and docs/decisions.md ("Features: one path").
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .. import config
from ..config import FeatureConfig
from .geometry import Atlas, crop_grid, rect_frames, sample

YUV_MATRIX = np.array([[0.30, 0.5881, 0.1118],
                       [-0.15, -0.2941, 0.3882],
                       [0.35, -0.2941, -0.0559]], dtype=np.float64)   # Lenz step 5
YUV_SCALE = np.array([255.0, 128.0, 128.0])

__all__ = ["YUV_MATRIX", "YUV_SCALE", "fit_table_surface", "rgb_to_yuv", "open3d_normal_image", "image_channels",
           "masked_depth", "remove_depth_outliers", "fill_holes", "patch_normals", "point_cloud_normals",
           "colour", "area_average", "extract_chunk"]


# =========================================================================== per image (steps 1, 4, 5, 6)
def fit_table_surface(depth: np.ndarray, step: int = 4, inlier_m=(0.05, 0.03, 0.02, 0.01, 0.01, 0.01)):
    """Robust per-image table model (option ``remove_table_plane``, docs/method.md s.2): a
    quadratic surface in pixel coordinates fitted to the valid depth of a ``step``-px subsample.

    The ``d.tiff`` range of a flat table is not linear in pixel coordinates, hence quadratic.
    Seeded on the central quarter of the image (where Cornell's table is), then refitted on all
    points within ``inlier_m`` metres of the previous fit (shrinking thresholds), so the object
    and off-table surfaces are rejected. Returns the fitted surface (H,W) float32 (metres).
    """
    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    yy, xx = np.mgrid[0:H:step, 0:W:step]
    z = depth[::step, ::step].ravel()
    x = (xx.ravel() - W / 2) / W
    y = (yy.ravel() - H / 2) / H
    A = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=-1)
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


def rgb_to_yuv(rgb) -> torch.Tensor:
    """Lenz step 5: (..., 3) RGB 0..255 -> (..., 3) float32 ``Y/255, U/128, V/128``, channels last.

    Y = .3R + .5881G + .1118B, U = -.15R - .2941G + .3882B, V = .35R - .2941G - .0559B. Linear,
    so it commutes with the crop and the resize: done once per image."""
    rgb = torch.as_tensor(rgb)
    m = torch.as_tensor(YUV_MATRIX / YUV_SCALE[:, None], dtype=torch.float32, device=rgb.device)
    return (rgb.to(torch.float32).reshape(-1, 3) @ m.T).view(rgb.shape)


def open3d_normal_image(points: np.ndarray, radius: float = 0.01, max_nn: int = 30) -> np.ndarray:
    """Per-pixel normals (H,W,3) from per-pixel points (H,W,3) metres, NaN = none (Lenz step 4,
    3-D alternative): Open3D ``estimate_normals`` (hybrid radius/kNN), oriented towards the
    camera at the origin, then negated so +z points away from the camera like
    :func:`patch_normals`; zeros where there is no point."""
    import open3d as o3d                          # optional, heavy: only for cfg.normals == "open3d"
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


def _as_batch(a, dtype, device, ndim):
    if isinstance(a, np.ndarray):
        a = np.ascontiguousarray(a)
        a = a if a.flags.writeable else a.copy()
    t = torch.as_tensor(a)
    if t.dim() == ndim - 1:
        t = t.unsqueeze(0)
    return t.to(device=device, dtype=dtype)


def _check_cfg(cfg: FeatureConfig) -> None:
    if cfg.normals not in ("patch", "open3d"):
        raise ValueError(f"cfg.normals must be 'patch' or 'open3d', not {cfg.normals!r}")
    if cfg.antialias not in ("mipmap", "none"):
        raise ValueError(f"cfg.antialias must be 'mipmap' or 'none', not {cfg.antialias!r}")
    if cfg.preset not in config.FEATURE_PRESETS:
        raise ValueError(f"cfg.preset must be one of {config.FEATURE_PRESETS}, not {cfg.preset!r}")
    if cfg.preset == "lenz" and cfg.normals != "patch":
        raise ValueError("the 'lenz' feature preset computes normals from the depth patch (cfg.normals='patch')")


def image_channels(rgb, depth, cfg: FeatureConfig, points, device):
    """The per-image work, once per image: an :class:`~bnsae.features.geometry.Atlas` of the
    channels ``d * valid, valid, Y, U, V [, n_x, n_y, n_z]`` and their mip levels, and a flag
    per image whether Open3D normals exist.

    Step 1: depth in metres, 0 = no data, minus :func:`fit_table_surface` with
    ``cfg.remove_table_plane``; step 5: :func:`rgb_to_yuv`; step 4 with ``cfg.normals ==
    "open3d"``: :func:`open3d_normal_image` of the point cloud; step 6's prefilter: the mip
    levels (``cfg.mip_levels``, ``default`` preset with ``antialias = "mipmap"`` only).
    Depth is cropped as ``crop(d * valid) / crop(valid)`` (:func:`masked_depth`), so holes do
    not bleed into the interpolation."""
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
    _check_cfg(cfg)
    levels = cfg.mip_levels if cfg.antialias == "mipmap" and cfg.preset == "default" else 0
    C = 8 if cfg.normals == "open3d" else 5
    atlas = Atlas.empty(B, H, W, C, levels, device)
    l0 = atlas.level0                                                        # (B,H,W,C), written in place
    torch.mul(dt, vt, out=l0[..., 0])
    l0[..., 1] = vt
    l0[..., 2:5] = rgb_to_yuv(_as_batch(rgb, torch.float32, device, 4))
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


# =========================================================================== step 3: depth
def masked_depth(crops: torch.Tensor, inside: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """The cropped depth and its binary mask, written into ``out`` (n,2,P,P) as ``[d, m]``.

    ``crops`` (C,n,P,P) of :func:`image_channels`' atlas: ``d = crop(d * valid) / crop(valid)``
    and ``m = 1`` where ``crop(valid) > 0.5`` and the sample is inside the rectangle and image
    (``inside`` (n,P,P)); ``d = 0`` where ``m = 0``. Packed for :func:`fill_holes`."""
    d, m = out[:, 0], out[:, 1]
    valid = crops[1]
    torch.gt(valid, 0.5, out=m)
    m.mul_(inside)
    torch.clamp(valid, min=0.5, out=d)                 # where valid <= 0.5 the sample is masked anyway
    torch.div(crops[0], d, out=d)
    d.mul_(m)
    return out


def remove_depth_outliers(d: torch.Tensor, m: torch.Tensor, sigma: float = 4.0, passes: int = 2):
    """Lenz step 3, per rectangle, in place: the depth minus its masked mean, then ``passes``
    times {values with |d| > ``sigma`` * masked std masked out, mean removed again}.

    ``d``, ``m`` (n, ...) float tensors, ``m`` binary and ``d`` 0 where ``m`` is 0 (as
    :func:`masked_depth` leaves them); both must be viewable as (n, -1). Returns ``(d, m)``:
    ``d`` centred on the kept samples and 0 elsewhere. As ``d`` stays centred and zero outside
    the mask, the masked sums are plain sums (one reduction each)."""
    n = d.shape[0]
    d2, m2 = d.view(n, -1), m.view(n, -1)
    cnt = m2.sum(1).clamp_min_(1.0)
    d2.sub_((d2.sum(1) / cnt)[:, None]).mul_(m2)
    keep = None
    for _ in range(int(passes)):
        thr = torch.linalg.vector_norm(d2, dim=1).div_(cnt.sqrt()).mul_(float(sigma))
        keep = torch.abs(d2, out=keep)                   # comparisons straight into d's dtype (no bool
        torch.le(keep, thr[:, None], out=keep)           # tensor and cast: ~3x cheaper on CPU)
        m2.mul_(keep)
        d2.mul_(keep)
        cnt = m2.sum(1).clamp_min_(1.0)
        d2.sub_((d2.sum(1) / cnt)[:, None]).mul_(m2)
    return d, m


_PYRAMIDS: dict = {}
LINEAR_MAPS_MAX = 64          # fill_holes evaluates square patches up to this side as precomputed linear maps


def _push_pull_maps(P: int, device) -> tuple:
    """The push-pull of a P x P patch as linear maps, built once per P by pushing the identity
    basis through ``avg_pool2d`` / ``interpolate``: ``down`` (P*P, T) gives all coarser levels
    (2x2 means with ``ceil_mode``, P/2 ... 1x1, T cells in all) in one matrix product; ``ups[l]``
    (cells of level l+1, cells of level l) the bilinear upsampling from level l+1 to level l
    (level 0 = P x P); ``spans[l]`` the columns of level l (l >= 1) in ``down``'s output;
    ``from1`` (P even): ``down`` expressed on level 1 (level 1 itself, then the coarser levels)."""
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
            from1 = None
            if P % 2 == 0 and P >= 4:
                h = P // 2
                e1 = torch.eye(h * h, dtype=torch.float64).reshape(h * h, 1, h, h)
                lv1, t = [e1], e1
                while t.shape[-1] > 1 or t.shape[-2] > 1:
                    t = F.avg_pool2d(t, 2, ceil_mode=True)
                    lv1.append(t)
                from1 = torch.cat([lv.reshape(h * h, -1) for lv in lv1], 1).to(device=device, dtype=torch.float32)
        _PYRAMIDS[key] = (down.to(device=device, dtype=torch.float32), ups, spans, from1)
    return _PYRAMIDS[key]


def _pull_up_maps(dm: torch.Tensor, rows=None) -> torch.Tensor:
    """:func:`fill_holes`' upsampled coarser level (n,P,P) of a square patch by the maps of
    :func:`_push_pull_maps`: level 1 by 2x2 sums (P even, cheaper than the P*P-row product), all
    coarser levels of ``d * m`` and ``m`` in one product, then one small product per level up.
    ``rows = (a0, a1)``: only the patch rows ``a0:a1`` of the result (n, a1 - a0, P), for ``dm``
    zero outside those rows (the push then reads only the level-1 cells under them)."""
    n, _, P, _ = dm.shape
    if P == 1:
        return dm.new_zeros((n, 1, 1))
    down, ups, spans, from1 = _push_pull_maps(P, dm.device)
    if dm.dtype != torch.float32:                                        # float32 maps; others cast
        down, from1 = down.to(dm.dtype), None if from1 is None else from1.to(dm.dtype)
        ups = [u.to(dm.dtype) for u in ups]
    a0, a1 = (0, P) if rows is None else (int(rows[0]), int(rows[1]))
    if from1 is not None:
        c0, c1 = a0 // 2, (a1 + 1) // 2                                  # level-1 rows under a0:a1
        d = dm[..., 2 * c0:2 * c1, :]
        l1 = d[..., 0::2, 0::2] + d[..., 0::2, 1::2]
        l1.add_(d[..., 1::2, 0::2]).add_(d[..., 1::2, 1::2]).mul_(0.25)
        pyr = (l1.reshape(2 * n, -1) @ from1[c0 * (P // 2):c1 * (P // 2)]).view(n, 2, -1)
    else:
        pyr = (dm.reshape(2 * n, P * P) @ down).view(n, 2, -1)          # all levels, means of d*m and m
    w = pyr[:, 1]
    unknown = (w <= 1e-6).to(dm.dtype)
    ratio = pyr[:, 0] / w.clamp_min(1e-12)                              # 0 in unknown cells (d*m = 0 there)
    L = len(spans) - 1
    lo, hi = spans[L]
    filled = ratio[:, lo:hi]                                            # 1x1: patch mean (0 if empty)
    for lvl in range(L - 1, 0, -1):
        lo, hi = spans[lvl]
        up = filled @ ups[lvl]
        filled = torch.addcmul(ratio[:, lo:hi], up, unknown[:, lo:hi])   # where(known, ratio, up)
    return (filled @ ups[0][:, a0 * P:a1 * P]).view(n, a1 - a0, P)


def _pull_up_pooled(dm: torch.Tensor) -> torch.Tensor:
    """The same upsampled coarser level (n,H,W) for any patch size, level by level with
    ``avg_pool2d`` and ``interpolate`` (the ``lenz`` preset's native-resolution crops)."""
    levels = [dm]
    while levels[-1].shape[-1] > 1 or levels[-1].shape[-2] > 1:
        levels.append(F.avg_pool2d(levels[-1], 2, ceil_mode=True))
    if len(levels) == 1:
        return torch.zeros_like(dm[:, 0])
    top = levels[-1]
    filled = top[:, :1] / top[:, 1:].clamp_min(1e-12)
    for lv in reversed(levels[1:-1]):
        up = F.interpolate(filled, size=lv.shape[-2:], mode="bilinear", align_corners=False)
        filled = torch.where(lv[:, 1:] > 1e-6, lv[:, :1] / lv[:, 1:].clamp_min(1e-12), up)
    return F.interpolate(filled, size=dm.shape[-2:], mode="bilinear", align_corners=False)[:, 0]


def fill_holes(dm: torch.Tensor, out: torch.Tensor | None = None, linear_maps: bool | None = None) -> torch.Tensor:
    """Lenz step 3's hole filling, batched: push-pull on ``dm`` (n,2,H,W) = ``[d, m]`` (depth 0
    in the holes, binary mask; as :func:`masked_depth` packs them) -> filled depth (n,H,W).

    Push: masked 2x2 means (``ceil_mode``) down to 1x1. Pull: from the coarsest level up, each
    level's cells without data take the bilinear upsampling of the coarser filled level; known
    pixels keep their value, all-empty patches become 0. Inside a hole this is a smooth
    interpolation of the surrounding depth, beyond the valid region roughly nearest neighbour:
    a batched stand-in for Lenz's linear-then-nearest ``griddata``. ``linear_maps`` (default:
    square patches up to :data:`LINEAR_MAPS_MAX`) evaluates the pyramid as precomputed matrix
    products (one for all coarser levels) instead of level by level: the same operator."""
    n, _, H, W = dm.shape
    if linear_maps is None:
        linear_maps = H == W <= LINEAR_MAPS_MAX
    up = _pull_up_maps(dm) if linear_maps else _pull_up_pooled(dm)
    return torch.addcmul(dm[:, 0], up, 1.0 - dm[:, 1], out=out)     # d + up * (1 - m): d = 0 in holes


# =========================================================================== step 4: normals
def patch_normals(z: torch.Tensor, sx: torch.Tensor, sy: torch.Tensor | None = None,
                  out: torch.Tensor | None = None) -> torch.Tensor:
    """Lenz step 4: unit surface normals (n,3,H,W) of the filled depth patch ``z`` (n,H,W) in metres.

    As MATLAB ``surfnorm`` on Lenz's native-resolution patch with depth in mm: the gradient
    (MATLAB ``gradient``: central differences, one-sided at the edges) in mm of depth per
    *image* pixel, i.e. the crop-grid gradient divided by ``sx`` / ``sy`` (n,), the image pixels
    per crop pixel (``sy`` defaults to ``sx``), and ``n = (-dz/dx, -dz/dy, 1) / |.|`` (pointing
    to larger depth), in the crop frame: rotating image and rectangle together leaves it unchanged.
    Written into ``out`` (n,3,H,W) when given."""
    if z.dim() == 4:
        z = z[:, 0]
    n, H, W = z.shape
    out = z.new_empty((n, 3, H, W)) if out is None else out
    sy = sx if sy is None else sy
    nx, ny, nz = out[:, 0], out[:, 1], out[:, 2]
    if W >= 2:
        torch.sub(z[:, :, 2:], z[:, :, :-2], out=nx[:, :, 1:-1])
        torch.sub(z[:, :, 1:2], z[:, :, 0:1], out=nx[:, :, 0:1])
        torch.sub(z[:, :, -1:], z[:, :, -2:-1], out=nx[:, :, -1:])
        nx[:, :, ::W - 1].mul_(2.0)
        nx.mul_((-500.0 / sx.to(z.dtype))[:, None, None])    # -1000 mm/m * 0.5 (central) / (image px per crop px)
    else:
        nx.zero_()
    if H >= 2:
        torch.sub(z[:, 2:], z[:, :-2], out=ny[:, 1:-1])
        torch.sub(z[:, 1:2], z[:, 0:1], out=ny[:, 0:1])
        torch.sub(z[:, -1:], z[:, -2:-1], out=ny[:, -1:])
        ny[:, ::H - 1].mul_(2.0)
        ny.mul_((-500.0 / sy.to(z.dtype))[:, None, None])
    else:
        ny.zero_()
    torch.mul(nx, nx, out=nz)
    nz.addcmul_(ny, ny).add_(1.0).rsqrt_()
    nx.mul_(nz)
    ny.mul_(nz)
    return out


def point_cloud_normals(crops: torch.Tensor, rects: torch.Tensor) -> torch.Tensor:
    """Lenz step 4 from Open3D normals (``cfg.normals == "open3d"``): the cropped camera-frame
    normals (``crops[5:8]``) rotated in-plane into each rectangle's crop frame (assuming camera
    x, y run along image columns, rows) and renormalised -> (n,3,P,P)."""
    _, ex, ey, _, _ = rect_frames(rects)
    n3 = crops[5:8]
    ncx = n3[0] * ex[:, 0, None, None] + n3[1] * ex[:, 1, None, None]
    ncy = n3[0] * ey[:, 0, None, None] + n3[1] * ey[:, 1, None, None]
    ncz = n3[2]
    inv = torch.rsqrt((ncx * ncx + ncy * ncy + ncz * ncz).clamp_min(1e-12))
    return torch.stack([ncx * inv, ncy * inv, ncz * inv], dim=1)


# =========================================================================== steps 5, 6
def colour(crops: torch.Tensor, inside: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """Lenz step 5 on the crop: Y, U, V (already converted per image by :func:`rgb_to_yuv`),
    zero outside the rectangle and image, written into ``out`` (n,3,P,P)."""
    return torch.mul(crops[2:5].transpose(0, 1), inside[:, None], out=out)


def area_average(x: torch.Tensor, md: torch.Tensor, mc: torch.Tensor, k: int, out: torch.Tensor):
    """Lenz step 6 with ``cfg.oversample = k > 1``: the (n,7,kS,kS) samples area-averaged (box
    filter) down to ``out`` (n,7,S,S); returns the soft depth and colour masks (n,S,S)."""
    out.copy_(F.avg_pool2d(x, k))
    return F.avg_pool2d(md[:, None], k)[:, 0].clamp_(0, 1), F.avg_pool2d(mc[:, None], k)[:, 0].clamp_(0, 1)


# =========================================================================== steps 2-6 composed
def extract_chunk(atlas: Atlas, has_o3d, rects, image_index, cfg: FeatureConfig, x_out: torch.Tensor, block=None):
    """Lenz steps 2-6 of the ``default`` preset for one chunk of rectangles, written into
    ``x_out`` (n,7,S,S) in channel order D, Y, U, V, Nx, Ny, Nz; returns the depth mask ``md``
    and the colour (inside) mask ``mc``, (n,S,S) each, soft when ``cfg.oversample > 1``.

    Steps 3-4 run on the ``oversample * S`` sampling grid of the prefiltered image, not at
    native resolution as in Lenz (docs/features.md, section 5). (The ``lenz`` preset's chunks
    go to :func:`bnsae.features.lenz.extract_lenz` instead.) ``block = (i0, i1, j0, j1)`` other
    than the whole crop: every rectangle's crop lies inside these rows and columns
    (:func:`~bnsae.features.geometry.crop_blocks`), so only they are computed and written, and
    the masks returned are the block's (n,r,c) (:func:`_extract_block`; without oversampling
    and Open3D normals, else the whole crop as without ``block``)."""
    k = max(int(cfg.oversample), 1)
    P = cfg.size * k
    n = rects.shape[0]
    if block is not None and (k > 1 or atlas.C > 5 or tuple(int(v) for v in block) == (0, P, 0, P)):
        block = None
    if block is not None:
        return _extract_block(atlas, rects, image_index, cfg, x_out, tuple(int(v) for v in block))
    grid, inside, s, _ = crop_grid(atlas, rects, image_index, P)              # step 2 (+ 6: scale, level)
    crops = sample(atlas, grid)
    xb = x_out if k == 1 else x_out.new_empty((n, 7, P, P))
    dm = masked_depth(crops, inside, crops.new_empty((n, 2, P, P)))           # step 3
    remove_depth_outliers(dm[:, 0], dm[:, 1], cfg.outlier_sigma, cfg.outlier_passes)
    z = fill_holes(dm, out=xb[:, 0])
    patch_normals(z, s, s, out=xb[:, 4:7])                                    # step 4
    if atlas.C > 5:
        use = has_o3d[image_index][:, None, None, None]
        xb[:, 4:7] = torch.where(use, point_cloud_normals(crops, rects), xb[:, 4:7])
    colour(crops, inside, out=xb[:, 1:4])                                     # step 5
    z.mul_(inside)                                                            # zero outside rectangle/image
    xb[:, 4:7].mul_(inside[:, None])
    if k == 1:
        return dm[:, 1], inside
    return area_average(xb, dm[:, 1], inside, k, x_out)                       # step 6


def _extract_block(atlas: Atlas, rects, image_index, cfg: FeatureConfig, xb: torch.Tensor, block):
    """:func:`extract_chunk` of rectangles whose crops lie inside ``block``: the block's features
    written into ``x_out[:, :, i0:i1, j0:j1]`` (the rest of ``x_out`` is not written: it is the
    padding, zero in every channel and mask), and the depth and colour masks of the block
    (n,r,c). Steps 2, 3's mask and 5 on the block's samples; with the block's columns the whole
    crop width (the search's windows are at least as wide as high), the outlier statistics on
    the block's rows and the hole filling and normals on them and one row either side (the
    normals' central differences), which is all the block's values read; else steps 3-4 on the
    whole crop."""
    i0, i1, j0, j1 = block
    S = cfg.size
    n = rects.shape[0]
    grid, ins_b, s, _ = crop_grid(atlas, rects, image_index, S, block=block)    # step 2 on the block
    crops = sample(atlas, grid)                                                # (C,n,r,c)
    dm = crops.new_zeros((n, 2, S, S))
    masked_depth(crops, ins_b, dm[:, :, i0:i1, j0:j1])                         # step 3
    colour(crops, ins_b, out=xb[:, 1:4, i0:i1, j0:j1])                        # step 5
    if (j0, j1) != (0, S) or not LINEAR_MAPS_MAX >= S or S < 4 or S % 2:
        remove_depth_outliers(dm[:, 0], dm[:, 1], cfg.outlier_sigma, cfg.outlier_passes)
        z = fill_holes(dm)
        nrm = patch_normals(z, s, s)                                          # step 4
        a0 = 0
    else:
        remove_depth_outliers(dm[:, 0, i0:i1], dm[:, 1, i0:i1], cfg.outlier_sigma, cfg.outlier_passes)
        a0, a1 = max(i0 - 1, 0), min(i1 + 1, S)                                # rows the normals read
        up = _pull_up_maps(dm, (a0, a1))
        z = torch.addcmul(dm[:, 0, a0:a1], up, 1.0 - dm[:, 1, a0:a1])         # fill_holes on those rows
        nrm = patch_normals(z, s, s)                                          # step 4, (n,3,a1-a0,S)
    rows, cols = slice(i0 - a0, i1 - a0), slice(j0, j1)
    torch.mul(z[:, rows, cols], ins_b, out=xb[:, 0, i0:i1, j0:j1])            # zero outside rectangle/image
    torch.mul(nrm[:, :, rows, cols], ins_b[:, None], out=xb[:, 4:7, i0:i1, j0:j1])
    return dm[:, 1, i0:i1, j0:j1], ins_b
