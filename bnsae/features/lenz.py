"""The ``lenz`` feature preset: Lenz et al.'s MATLAB feature code as it runs, batched in torch.

Lenz, Lee & Saxena (IJRR 2015), public release ``deepGraspingCode``; docs/method.md s.3 and
docs/features.md, section 2.
One call handles a chunk of rectangles of a batch of images; every step is a
tensor operation over the chunk (no per-rectangle Python loop):

=====================================  ==============================================
Lenz's step                             here
=====================================  ==============================================
``orientedRGBDRectangle``               :func:`_forward_rotate`: every image pixel
                                        (1-based file coordinates) inside the rotated
                                        rectangle is written to the rounded rotated
                                        position (a scatter; of several pixels that
                                        land on one crop pixel the last in MATLAB's
                                        column-major order wins, as ``newChannel(newInd)
                                        = channel(inRect)``); crop pixels that receive
                                        none stay 0 (the rotation holes)
``getNewFeatFromRGBD``: mask            depth != 0 (no data and rotation holes)
``removeOutliers`` x2                   :func:`_remove_outliers` (4 std, std over N-1)
``smartInterpMaskedData``               :func:`_fill`: 3x3 mean of known neighbours,
                                        then :func:`~bnsae.features.steps.fill_holes`
                                        for larger holes (Lenz:
                                        linear Delaunay interpolation, then nearest)
``getSurfNorm`` (``surfnorm``)          :func:`_surfnorm`: central differences inside,
                                        second-order one-sided at the crop's edges (the
                                        quadratic extrapolation of MATLAB's
                                        ``surfnorm``), at native resolution, depth in mm
``padImage`` / ``padMaskedImage2``      :func:`_imresize_matrices`: Octave/MATLAB
                                        ``imresize`` to ``[24 NaN]`` or ``[NaN 24]``,
                                        bicubic (a = -0.5) with antialiasing, symmetric
                                        border, unnormalised kernel, as two batched
                                        matrix products per chunk; centred with MATLAB's
                                        ``round((24 - n) / 2) + 1``
``rgb2yuv``, ``/255, /128, /128``       done per image before the crop (linear, so it
                                        commutes with the crop and the resize)
=====================================  ==============================================

Masks: the depth mask is the resized 0/1 mask (soft, bicubic overshoot included, as
Lenz's; > 0.75 binarises it later), the colour mask is 1 on the resized patch and 0 on
the padding. Depth is returned in metres (mean removed), like the default preset.
``cfg.lenz_rotation_holes = False`` fills the rotation holes before step 3 (see
docs/features.md).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .steps import fill_holes

PIXEL_BUDGET = 3_000_000       # bounding-box pixels per sub-chunk (memory of the scatter)


def _mround(x: torch.Tensor) -> torch.Tensor:
    """MATLAB ``round`` (half away from zero) for non-negative values."""
    return torch.floor(x + 0.5)


def _geometry(rects: torch.Tensor, H: int, W: int):
    """Per rectangle (float64): cos, sin of Lenz's angle ``atan2(y1 - y2, x1 - x2)``, the
    rotated p1 and p3, and the 1-based pixel bounding box (clipped to the image)."""
    r = rects.to(torch.float64)
    ang = torch.atan2(r[:, 0, 1] - r[:, 1, 1], r[:, 0, 0] - r[:, 1, 0])
    c, s = torch.cos(ang), torch.sin(ang)

    def rot(p):                                   # [x y] * [c -s; s c]
        return p[..., 0] * c + p[..., 1] * s, -p[..., 0] * s + p[..., 1] * c

    q1, q3 = rot(r[:, 0]), rot(r[:, 2])
    x0 = torch.floor(r[..., 0].min(1).values).clamp(1, W)
    x1 = torch.ceil(r[..., 0].max(1).values).clamp(1, W)
    y0 = torch.floor(r[..., 1].min(1).values).clamp(1, H)
    y1 = torch.ceil(r[..., 1].max(1).values).clamp(1, H)
    return c, s, q1, q3, (x0, x1, y0, y1)


def _forward_rotate(level0: torch.Tensor, image_index: torch.Tensor, rects: torch.Tensor):
    """``orientedRGBDRectangle`` for n rectangles: crops (n, C, Hm, Wm) of ``level0``
    (B, H, W, C), the assigned-pixel flag (n, Hm, Wm) and the crop sizes Hc, Wc (n,)."""
    B, H, W, C = level0.shape
    n = rects.shape[0]
    dev = level0.device
    c, s, q1, q3, (x0, x1, y0, y1) = _geometry(rects, H, W)
    bw = int((x1 - x0).max().item()) + 1 if n else 1
    bh = int((y1 - y0).max().item()) + 1 if n else 1
    X = x0[:, None, None] + torch.arange(bw, device=dev, dtype=torch.float64)[None, None, :]
    Y = y0[:, None, None] + torch.arange(bh, device=dev, dtype=torch.float64)[None, :, None]
    ok = (X <= x1[:, None, None]) & (Y <= y1[:, None, None])
    cc, ss = c[:, None, None], s[:, None, None]
    xr = X * cc + Y * ss                                          # (n,bh,bw)
    yr = -X * ss + Y * cc
    # pointsInAARect: sign(a - b) ~= sign(a - c), i.e. a between b and c, ends included
    lox, hix = torch.minimum(q1[0], q3[0])[:, None, None], torch.maximum(q1[0], q3[0])[:, None, None]
    loy, hiy = torch.minimum(q1[1], q3[1])[:, None, None], torch.maximum(q1[1], q3[1])[:, None, None]
    inr = ok & (xr >= lox) & (xr <= hix) & (yr >= loy) & (yr <= hiy)
    inf = torch.tensor(float("inf"), dtype=torch.float64, device=dev)
    mx = torch.where(inr, xr, inf).flatten(1).amin(1)
    my = torch.where(inr, yr, inf).flatten(1).amin(1)
    any_in = inr.flatten(1).any(1)
    zero = torch.zeros_like(mx)
    Wc = torch.where(any_in, _mround(torch.where(inr, xr, -inf).flatten(1).amax(1) - mx + 1), zero).long()
    Hc = torch.where(any_in, _mround(torch.where(inr, yr, -inf).flatten(1).amax(1) - my + 1), zero).long()
    Wm, Hm = max(int(Wc.max().item()) if n else 1, 1), max(int(Hc.max().item()) if n else 1, 1)
    col = torch.floor(xr - (mx - 0.5)[:, None, None]).long().clamp_(0, Wm - 1)   # round(newPoints) - 1
    row = torch.floor(yr - (my - 0.5)[:, None, None]).long().clamp_(0, Hm - 1)
    # scatter over all bounding-box pixels, those outside the rectangle to a dump cell; of
    # several pixels on one crop pixel the largest column-major position wins (MATLAB's
    # last assignment), and that position gives the source pixel back
    ridx = torch.arange(n, device=dev)[:, None, None]
    dump = n * Hm * Wm
    target = row.mul_(Wm).add_(col).add_(ridx * (Hm * Wm)).masked_fill_(~inr, dump).view(-1)
    order = ((X.long() - 1) * H + (Y.long() - 1)).expand_as(col)       # MATLAB's column-major position
    prio = torch.full((dump + 1,), -1, dtype=torch.long, device=dev)
    prio.scatter_reduce_(0, target, order.reshape(-1), reduce="amax", include_self=True)
    prio = prio[:dump]
    assigned = prio >= 0
    pr = prio.clamp_min(0)
    b = torch.arange(n, device=dev).repeat_interleave(Hm * Wm)
    src = (image_index[b] * H + pr % H) * W + pr // H
    vals = level0.reshape(-1, C)[src] * assigned[:, None].to(level0.dtype)
    crops = vals.view(n, Hm, Wm, C).permute(0, 3, 1, 2).contiguous()
    return crops, assigned.view(n, Hm, Wm), Hc, Wc


def _neighbour_mean(v: torch.Tensor, w: torch.Tensor):
    """3x3 mean of ``v`` (n,C,H,W) over the cells with weight ``w`` (n,1,H,W) = 1; and
    whether any such neighbour exists (n,1,H,W)."""
    C = v.shape[1]
    s = F.avg_pool2d(torch.cat([v * w, w], 1), 3, stride=1, padding=1, count_include_pad=True)
    cnt = s[:, C:]
    return s[:, :C] / cnt.clamp_min(1e-12), cnt > 0.5 / 9


def _remove_outliers(d: torch.Tensor, m: torch.Tensor, sigma: float, passes: int):
    """``removeOutliers`` ``passes`` times on (n,H,W): minus the masked mean, values with
    |d| > sigma * masked std (N-1, as MATLAB's ``nanstd``) masked out, mean removed
    again; masked entries 0."""
    for _ in range(passes):
        cnt = m.sum((1, 2))
        d = (d - ((d * m).sum((1, 2)) / cnt.clamp_min(1.0))[:, None, None]) * m
        std = ((d * d).sum((1, 2)) / (cnt - 1).clamp_min(1.0)).sqrt()
        m = m * (d.abs() <= sigma * std[:, None, None]).to(d.dtype)
        cnt = m.sum((1, 2))
        d = (d - ((d * m).sum((1, 2)) / cnt.clamp_min(1.0))[:, None, None]) * m
    return d, m


def _fill(d: torch.Tensor, m: torch.Tensor, incrop: torch.Tensor) -> torch.Tensor:
    """``smartInterpMaskedData`` stand-in on (n,H,W): each unknown cell with a known
    3x3 neighbour takes their mean (the isolated rotation holes, where Lenz's linear
    interpolation is a local average too), the rest the push-pull filling of
    :func:`~bnsae.features.steps.fill_holes` (level by level: the crops' sizes vary)."""
    v, has = _neighbour_mean(d[:, None], m[:, None])
    known = m[:, None] > 0.5
    d1 = torch.where(known, d[:, None], torch.where(has, v, torch.zeros_like(v)))[:, 0]
    m1 = (known | has)[:, 0]
    left = ((~m1) & incrop).flatten(1).any(1)          # larger holes: push-pull, only where needed
    if bool(left.any()):
        sel = torch.nonzero(left).squeeze(1)
        d1[sel] = fill_holes(torch.stack([d1[sel], m1[sel].to(d.dtype)], 1), linear_maps=False)
    return d1


def _surfnorm(z: torch.Tensor, Hc: torch.Tensor, Wc: torch.Tensor) -> torch.Tensor:
    """Unit normals (n,3,H,W) of depth ``z`` (n,H,W) in mm on each crop's own Hc x Wc
    grid, as MATLAB ``surfnorm(z)``: gradient along columns/rows by central differences,
    at the first/last column/row ``(-3 z0 + 4 z1 - z2) / 2`` (its quadratic border
    extrapolation), ``n = (-dz/dx, -dz/dy, 1) / |.|``. Crops shorter than 3 use simple
    differences (MATLAB's surfnorm rejects them)."""
    def grad(z, size, dim):
        L = z.shape[dim]
        zp = F.pad(z.unsqueeze(1), (2, 2, 2, 2), mode="replicate").squeeze(1)
        sl = lambda o: zp.narrow(dim, 2 + o, L).narrow(3 - dim, 2, z.shape[3 - dim])  # noqa: E731
        c0, p1, p2, m1, m2 = z, sl(1), sl(2), sl(-1), sl(-2)
        idx = torch.arange(L, device=z.device).view([1, L, 1] if dim == 1 else [1, 1, L])
        sz = size.view(-1, 1, 1)
        g = (p1 - m1) * 0.5
        first = torch.where(sz >= 3, (-3 * c0 + 4 * p1 - p2) * 0.5, p1 - c0)
        last = torch.where(sz >= 3, (3 * c0 - 4 * m1 + m2) * 0.5, c0 - m1)
        g = torch.where(idx == 0, first, g)
        g = torch.where(idx == sz - 1, last, g)
        return torch.where(sz >= 2, g, torch.zeros_like(g))

    gx = grad(z, Wc, 2)
    gy = grad(z, Hc, 1)
    inv = torch.rsqrt(gx * gx + gy * gy + 1.0)
    return torch.stack([-gx * inv, -gy * inv, inv], 1)


def _cubic(h: torch.Tensor) -> torch.Tensor:
    a = h.abs()
    a2, a3 = a * a, a * a * a
    return torch.where(a <= 1, 1.5 * a3 - 2.5 * a2 + 1,
                       torch.where(a <= 2, -0.5 * a3 + 2.5 * a2 - 4 * a + 2, torch.zeros_like(a)))


def _imresize_matrix(size: torch.Tensor, scale: torch.Tensor, n_out: torch.Tensor, start: torch.Tensor,
                     S: int, L: int) -> torch.Tensor:
    """(n, S, L) matrices: output pixel o (placed at ``start``, ``n_out`` of them) as a
    weighted sum of the ``size`` input pixels, as Octave's ``imresize`` (bicubic,
    antialiased when shrinking, kernel not renormalised, symmetric border padding)."""
    dev = size.device
    o = torch.arange(S, device=dev, dtype=torch.float64)[None, :]
    k = o - start[:, None]
    live = (k >= 0) & (k < n_out[:, None])
    sc = scale[:, None]
    idx = 0.5 + 0.5 / sc + k / sc                                 # 1-based source coordinate
    sk = torch.clamp(sc, max=1.0)                                 # kernel broadened by 1/scale
    pad = int(math.ceil(2.0 / float(sk.min()))) if size.numel() else 2
    shifts = torch.arange(1 - pad, pad + 1, device=dev, dtype=torch.float64)
    fl = torch.floor(idx)
    h = shifts[None, None, :] - (idx - fl)[..., None]              # (n,S,T)
    w = sk[..., None] * _cubic(sk[..., None] * h) * live[..., None]
    p = (fl[..., None] + shifts[None, None, :]) - 1                # 0-based, before padding
    sz = size.to(torch.float64)[:, None, None]
    m = torch.remainder(p, sz)
    odd = torch.remainder(torch.floor(p / sz), 2) == 1
    src = torch.where(odd, sz - 1 - m, m).long().clamp(0, L - 1)
    out = torch.zeros((size.shape[0], S, L), device=dev, dtype=torch.float64)
    out.scatter_add_(2, src.view(size.shape[0], S, -1), w.view(size.shape[0], S, -1))
    return out


def _imresize_matrices(Hc: torch.Tensor, Wc: torch.Tensor, S: int, Hm: int, Wm: int):
    """Row and column matrices of ``padImage``/``padMaskedImage2`` and the colour mask
    (n,S,S): the long side becomes S, the other ``ceil(n * S / long)``, centred."""
    Hf, Wf = Hc.to(torch.float64).clamp_min(1), Wc.to(torch.float64).clamp_min(1)
    tall = Hf > Wf                                                 # rRatio < cRatio
    out_r = torch.where(tall, torch.full_like(Hf, S), Hf * (S / Wf))
    out_c = torch.where(tall, Wf * (S / Hf), torch.full_like(Wf, S))
    sr, scl = out_r / Hf, out_c / Wf
    nr, nc = torch.ceil(out_r - 1e-9), torch.ceil(out_c - 1e-9)
    r0, c0 = _mround((S - nr) / 2), _mround((S - nc) / 2)
    Rr = _imresize_matrix(Hf, sr, nr, r0, S, Hm)
    Rc = _imresize_matrix(Wf, scl, nc, c0, S, Wm)
    o = torch.arange(S, device=Hc.device, dtype=torch.float64)
    inr = ((o[None] >= r0[:, None]) & (o[None] < (r0 + nr)[:, None])).to(torch.float32)
    inc = ((o[None] >= c0[:, None]) & (o[None] < (c0 + nc)[:, None])).to(torch.float32)
    return Rr.to(torch.float32), Rc.to(torch.float32), inr[:, :, None] * inc[:, None, :]


def extract_lenz(level0: torch.Tensor, rects: torch.Tensor, image_index: torch.Tensor, cfg,
                 x_out: torch.Tensor):
    """Lenz's steps 2-6 for a chunk of rectangles on ``level0`` (B,H,W,C) holding
    ``d * valid`` (metres), ``valid``, Y, U, V per pixel; features written into ``x_out``
    (n,7,S,S) (D in metres, mean removed; Y, U, V; Nx, Ny, Nz in Lenz's crop frame).
    Returns the depth mask and the colour mask, (n,S,S) each."""
    n = rects.shape[0]
    S = cfg.size
    md = x_out.new_zeros((n, S, S))
    mc = x_out.new_zeros((n, S, S))
    if n == 0:
        return md, mc
    # sub-chunks of rectangles of similar size (little padding in the common canvas),
    # bounded by bounding-box pixels (the scatter's memory)
    bw = rects[..., 0].amax(1) - rects[..., 0].amin(1) + 2
    bh = rects[..., 1].amax(1) - rects[..., 1].amin(1) + 2
    order = torch.argsort(torch.maximum(bw, bh))
    ext = torch.maximum(bw, bh)[order].to(torch.float64) ** 2
    csum = torch.cumsum(ext, 0)
    i0 = 0
    while i0 < n:
        base = float(csum[i0 - 1]) if i0 else 0.0
        i1 = int(torch.searchsorted(csum, torch.tensor(base + PIXEL_BUDGET, dtype=torch.float64)).item())
        i1 = min(max(i1, i0 + 1), n)
        sel = order[i0:i1]
        xo, mdo, mco = (x_out.new_empty((len(sel),) + x_out.shape[1:]), md.new_empty((len(sel), S, S)),
                        mc.new_empty((len(sel), S, S)))
        _extract_part(level0, rects[sel], image_index[sel], cfg, xo, mdo, mco)
        x_out[sel], md[sel], mc[sel] = xo, mdo, mco
        i0 = i1
    return md, mc


def _extract_part(level0, rects, image_index, cfg, x_out, md_out, mc_out):
    S = cfg.size
    crops, assigned, Hc, Wc = _forward_rotate(level0, image_index, rects)
    n, _, Hm, Wm = crops.shape
    dt = crops.dtype
    rr = torch.arange(Hm, device=crops.device)[None, :, None]
    cc = torch.arange(Wm, device=crops.device)[None, None, :]
    incrop = (rr < Hc[:, None, None]) & (cc < Wc[:, None, None])
    a = assigned[:, None].to(dt)
    if not cfg.lenz_rotation_holes:                 # fill the rotation holes before step 3
        v, has = _neighbour_mean(crops, a)
        hole = (~assigned[:, None]) & has & incrop[:, None]
        crops = torch.where(hole, v, crops)
        a = (a > 0.5) | hole
        a = a.to(dt)
    valid = (crops[:, 1] > 0.5) & (a[:, 0] > 0.5) & incrop
    m = valid.to(dt)
    d = crops[:, 0] * 1000.0 * m                    # mm, Lenz's unit
    d, m = _remove_outliers(d, m, float(cfg.outlier_sigma), int(cfg.outlier_passes))
    z = _fill(d, m, incrop) * incrop.to(dt)
    nrm = _surfnorm(z, Hc, Wc) * incrop[:, None].to(dt)
    Rr, Rc, colour_mask = _imresize_matrices(Hc, Wc, S, Hm, Wm)
    stack = torch.cat([z[:, None], m[:, None], nrm, crops[:, 2:5] * incrop[:, None].to(dt)], 1)   # (n,8,Hm,Wm)
    out = torch.matmul(torch.matmul(Rr[:, None], stack), Rc[:, None].transpose(-1, -2))      # (n,8,S,S)
    x_out[:, 0] = out[:, 0] / 1000.0
    x_out[:, 1:4] = out[:, 5:8]
    x_out[:, 4:7] = out[:, 2:5]
    md_out.copy_(out[:, 1])
    mc_out.copy_(colour_mask)
    empty = (Hc < 1) | (Wc < 1)                     # no pixel inside (Lenz's loader rejects these)
    if bool(empty.any()):
        x_out[empty] = 0
        md_out[empty] = 0
        mc_out[empty] = 0
