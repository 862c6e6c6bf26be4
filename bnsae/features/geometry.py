"""The oriented crop (Lenz step 2) and its sampling geometry (step 6: keep aspect, mip level).

One crop grid serves every caller: the feature extractor (:mod:`bnsae.features.extract`,
24 x 24 keep-aspect crops of the per-image channel :class:`Atlas`) and
:func:`crop_rectangles` (the baselines' stretched crops of any image stack).

The crop frame (docs/features.md, section 1) is a proper rotation of the image whatever the
file's vertex winding: crop columns run along ``p2 -> p1`` (Lenz's angle
``atan2(y1 - y2, x1 - x2)``), crop rows along that direction turned by +90 degrees in image
coordinates, and image pixel ``(col, row)`` has its centre at ``x = col, y = row``.
"""
from __future__ import annotations

import threading

import numpy as np
import torch
import torch.nn.functional as F

from ..rectangles import rect_frames  # the crop frame (Lenz step 2): one copy, in bnsae.rectangles

__all__ = ["rect_frames", "Atlas", "crop_grid", "crop_blocks", "sample", "crop_rectangles"]


# --------------------------------------------------------------------------- the atlas
_FREE_BUFFERS: list = []            # a few large scratch tensors kept for reuse (no fresh page faults)
_FREE_LOCK = threading.Lock()


def take_buffer(shape, device, dtype=torch.float32) -> torch.Tensor:
    """An uninitialised tensor of ``shape``, reusing one handed back by :func:`give_buffer`."""
    shape = tuple(int(v) for v in shape)
    with _FREE_LOCK:
        for i, t in enumerate(_FREE_BUFFERS):
            if tuple(t.shape) == shape and t.dtype == dtype and t.device == torch.device(device):
                return _FREE_BUFFERS.pop(i)
    return torch.empty(shape, device=device, dtype=dtype)


def give_buffer(t: torch.Tensor, keep: int = 2) -> None:
    """Keep ``t`` for a later :func:`take_buffer` (at most ``keep`` buffers are kept)."""
    with _FREE_LOCK:
        _FREE_BUFFERS.append(t)
        del _FREE_BUFFERS[:-keep]


class Atlas:
    """B images (B,C,H,W) and their area-averaged mip levels 1..L in one (1,C,B*R,W) tensor.

    Per image a block of R rows: level 0 (H x W), then level l (ceil(H/2^l) x ceil(W/2^l),
    left-aligned) below it. One ``grid_sample`` call then serves all rectangles of all images
    at any level; :func:`crop_grid` clamps each sample to its own image and level, so
    interpolation never reaches a neighbouring block. The levels are the antialiasing
    prefilter of Lenz's resize (step 6): a rectangle is sampled from the level whose 2x2 box
    matches its output pixel's footprint within a factor sqrt(2).

    Stored channels-last (memory ``(B*R, W, C)``): the C values one bilinear tap reads share a
    cache line (``grid_sample`` about 1.5x faster on CPU than planar, same values). ``images``
    may be given channels-last as ``(B,H,W,C)`` with ``channels_last=True``; :meth:`empty` +
    writing :attr:`level0` + :meth:`build_levels` builds one without intermediate copies.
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
    def empty(cls, B: int, H: int, W: int, C: int, levels: int, device, dtype=torch.float32) -> "Atlas":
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
        self.blocks = take_buffer((B, self.R, W, C), device, dtype)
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


# --------------------------------------------------------------------------- the crop grid
def _crop_lines(w: torch.Tensor, h: torch.Tensor, size: int, keep_aspect: bool = True):
    """The crop's sampling step and padding for rectangles of width ``w`` and height ``h`` (n,):
    ``(sx, sy, step, offx, offy, ins_x, ins_y)``, ``ins_x`` / ``ins_y`` (n,S) float32 1 where the
    crop column / row centre lies inside the rectangle (the inside flag is separable)."""
    if keep_aspect:
        sx = sy = step = torch.maximum(w, h) / size
        offx, offy = (size * sx - w) / 2, (size * sy - h) / 2
    else:
        sx, sy = w / size, h / size
        step = torch.maximum(sx, sy)
        offx = offy = torch.zeros_like(w)
    t = torch.arange(size, device=w.device, dtype=torch.float32)
    # crop-frame coordinates of the sample centres
    cx = (t[None, :] + 0.5) * sx[:, None] - offx[:, None]                     # (n,S) along ex
    cy = (t[None, :] + 0.5) * sy[:, None] - offy[:, None]                     # (n,S) along ey
    ins_x = ((cx >= 0) & (cx <= w[:, None])).to(torch.float32)
    ins_y = ((cy >= 0) & (cy <= h[:, None])).to(torch.float32)
    return sx, sy, step, offx, offy, ins_x, ins_y


def crop_blocks(rects, size: int, keep_aspect: bool = True) -> np.ndarray:
    """The rows and columns of each rectangle's ``size x size`` crop that lie inside it
    (:func:`crop_grid`'s ``inside`` is zero elsewhere, whatever the image): ``(n, 4)`` int64
    ``i0, i1, j0, j1`` (rows ``i0:i1``, columns ``j0:j1``; all zero for a degenerate rectangle).
    Lenz's keep-aspect crop pads the short side: a 90 x 10 px window fills 3 of 24 rows, so
    every crop feature and network input outside its block is zero (Lenz steps 6, 9)."""
    r = torch.as_tensor(np.asarray(rects, dtype=np.float32)).reshape(-1, 4, 2)
    _, _, _, w, h = rect_frames(r)
    ins_x, ins_y = _crop_lines(w, h, size, keep_aspect)[5:]
    out = np.zeros((r.shape[0], 4), dtype=np.int64)
    for k, ins in ((0, ins_y), (2, ins_x)):
        on = ins.numpy() > 0
        anyon = on.any(1)
        first = on.argmax(1)
        last = size - on[:, ::-1].argmax(1)
        out[:, k] = np.where(anyon, first, 0)
        out[:, k + 1] = np.where(anyon, last, 0)
    return out


def crop_grid(atlas: Atlas, rects: torch.Tensor, image_index: torch.Tensor, size: int, keep_aspect: bool = True,
              block=None):
    """Where the S x S crop of each rectangle samples ``atlas`` (Lenz step 2, with step 6's geometry).

    ``rects`` (n,4,2) float32, ``image_index`` (n,) long. Crop pixel ``(i, j)`` (row, column)
    has its centre at ``origin + (j + 1/2) sx ex + (i + 1/2) sy ey`` in the frame of
    :func:`rect_frames`. ``keep_aspect``: ``sx = sy = max(w, h) / S`` (the long side fills the
    crop, the short side is centred and padded, Lenz step 6); otherwise ``sx = w / S``,
    ``sy = h / S`` (stretched). Each rectangle reads the mip level nearest its sampling step
    (``round(log2(max(sx, sy)))``). The map from crop pixel to normalised atlas coordinates is
    affine, so the grid is the outer sum of its row and column terms, clamped to the level's
    block only for rectangles that reach its border.

    Returns ``grid`` (n,S,S,2) for ``grid_sample(..., align_corners=True)``, ``inside`` (n,S,S)
    float32 (1 where the sample centre lies inside the rectangle and the image) and the image
    pixels per crop pixel ``sx``, ``sy`` (n,). ``block = (i0, i1, j0, j1)``: only the crop rows
    ``i0:i1`` and columns ``j0:j1`` (``grid`` (n,r,c,2), ``inside`` (n,r,c)), e.g. the part of a
    keep-aspect crop inside its rectangles (:func:`crop_blocks`)."""
    dev = atlas.tensor.device
    n = rects.shape[0]
    i0, i1, j0, j1 = (0, size, 0, size) if block is None else (int(v) for v in block)
    o, ex, ey, w, h = rect_frames(rects)
    sx, sy, step, offx, offy, ins_x, ins_y = _crop_lines(w, h, size, keep_aspect)
    ti = torch.arange(i0, i1, device=dev, dtype=torch.float32)                # crop rows
    tj = torch.arange(j0, j1, device=dev, dtype=torch.float32)                # crop columns
    inside = ins_y[:, i0:i1, None] * ins_x[:, None, j0:j1]                    # (n,r,c), rows = crop y
    # image coordinates: xy(i, j) = a0 + j * du + i * dv
    a0 = o + (0.5 * sx - offx)[:, None] * ex + (0.5 * sy - offy)[:, None] * ey
    du, dv = sx[:, None] * ex, sy[:, None] * ey
    # samples off the image: only rectangles with a vertex off the image need the test
    H, W = atlas.H, atlas.W
    vx, vy = rects[..., 0], rects[..., 1]
    off_img = ((vx < -0.5) | (vx > W - 0.5) | (vy < -0.5) | (vy > H - 0.5)).any(1)
    if bool(off_img.any()):
        sel = torch.nonzero(off_img).squeeze(1)
        xy = (a0[sel, None, None, :] + tj[None, None, :, None] * du[sel, None, None, :]
              + ti[None, :, None, None] * dv[sel, None, None, :])
        x, y = xy[..., 0], xy[..., 1]
        in_img = (x >= -0.5) & (x <= W - 0.5) & (y >= -0.5) & (y <= H - 0.5)
        inside[sel] = inside[sel] * in_img.to(torch.float32)
    # mip level, level-local coordinates, block offset and normalisation as one affine map
    row0 = (image_index * atlas.R).to(torch.float32)
    if atlas.levels > 0:
        lvl = torch.round(torch.log2(step.clamp_min(1e-6))).clamp(0, atlas.levels).long()
        f = torch.pow(2.0, lvl.to(torch.float32))
        wl = torch.as_tensor(atlas.widths, device=dev, dtype=torch.float32)[lvl]
        hl = torch.as_tensor(atlas.heights, device=dev, dtype=torch.float32)[lvl]
        off = torch.as_tensor(atlas.offsets, device=dev, dtype=torch.float32)[lvl] + row0
    else:
        f = torch.ones_like(step)
        wl = torch.full_like(step, float(W))
        hl = torch.full_like(step, float(H))
        off = row0
    ax = 2.0 / max(W - 1, 1)
    ay = 2.0 / max(atlas.B * atlas.R - 1, 1)
    scale = torch.stack([ax / f, ay / f], 1)                                  # (n,2)
    shift = torch.stack([(0.5 / f - 0.5) * ax - 1.0, (0.5 / f - 0.5 + off) * ay - 1.0], 1)
    a0n = a0 * scale + shift
    dun, dvn = du * scale, dv * scale
    lo = torch.stack([torch.full_like(step, -1.0), off * ay - 1.0], 1)
    hi = torch.stack([(wl - 1) * ax - 1.0, (hl - 1 + off) * ay - 1.0], 1)
    # grid(i, j) = (a0n + j dun) + i dvn: the outer sum of a column and a row term (a batched
    # (S*S, 3) @ (3, 2) product costs ~5x more on CPU); clamp only where needed
    col = torch.addcmul(a0n[:, None, :], tj[None, :, None], dun[:, None, :])     # (n,c,2)
    row = ti[None, :, None] * dvn[:, None, :]                                   # (n,r,2)
    grid = row[:, :, None, :] + col[:, None, :, :]                              # (n,r,c,2)
    corners = grid[:, [0, 0, -1, -1], [0, -1, 0, -1]]                           # (n,4,2)
    clamp = ((corners < lo[:, None, :]) | (corners > hi[:, None, :])).flatten(1).any(1)
    if bool(clamp.any()):
        sel = torch.nonzero(clamp).squeeze(1)
        grid[sel] = torch.maximum(torch.minimum(grid[sel], hi[sel, None, None, :]), lo[sel, None, None, :])
    return grid, inside, sx, sy


def sample(atlas: Atlas, grid: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """The crops (C, n, r, c) of ``atlas`` at ``grid`` (n,r,c,2) of :func:`crop_grid`: one
    ``grid_sample`` call for all rectangles of all images (Lenz step 2)."""
    n, r, c = grid.shape[:3]
    out = F.grid_sample(atlas.tensor, grid.reshape(1, n * r, c, 2), mode=mode, padding_mode="border",
                        align_corners=True)
    return out[0].view(atlas.C, n, r, c)


def crop_rectangles(images: torch.Tensor, rects: torch.Tensor, image_index: torch.Tensor,
                    out_size: int, keep_aspect: bool = True, oversample: int = 1,
                    mode: str = "bilinear", mipmap: bool = False):
    """Oriented crops of all rectangles of a batch of images in one pass (Lenz steps 2, 6).

    ``images`` (B,C,H,W) float; ``rects`` (N,4,2) ``(x, y)`` vertices p1..p4; ``image_index``
    (N,) which image each rectangle is in. The grid of :func:`crop_grid`: ``keep_aspect`` keeps
    the aspect ratio (the long side becomes ``out_size``, the short side is zero-padded,
    centred), otherwise the rectangle is stretched to the square. Samples are taken at
    ``oversample * out_size`` with ``mode`` interpolation and area-averaged (box filter,
    ``avg_pool2d``) down to ``out_size``; with ``mipmap=True`` they are drawn from
    2x2-area-averaged image levels matched to each rectangle's sampling step (as the feature
    extractor does).

    Returns ``(crops (N,C,S,S), inside (N,1,S,S))``: crops are zero outside the
    rectangle/image; ``inside`` is the fraction of each output pixel's samples inside both.
    """
    k = max(int(oversample), 1)
    images = torch.as_tensor(images, dtype=torch.float32)
    atlas = Atlas(images, levels=3 if mipmap else 0)
    dev = atlas.tensor.device
    rects = torch.as_tensor(rects).to(device=dev, dtype=torch.float32).reshape(-1, 4, 2)
    image_index = torch.as_tensor(image_index).to(device=dev, dtype=torch.long).reshape(-1)
    P = out_size * k
    if rects.shape[0] == 0:
        crops, inside = images.new_zeros((0, atlas.C, P, P)), images.new_zeros((0, 1, P, P))
    else:
        grid, inside, _, _ = crop_grid(atlas, rects, image_index, P, keep_aspect)
        inside = inside[:, None]
        crops = sample(atlas, grid, mode).transpose(0, 1) * inside
    if k > 1:
        crops = F.avg_pool2d(crops, k)
        inside = F.avg_pool2d(inside, k)
    return crops, inside
