"""The batched extractor: Lenz steps 1-6 for many rectangles, and steps 1-9 for detection.

Entry points: :func:`raw_rectangle_features` (a batch of images, steps 1-6),
:func:`image_raw_features` (one image, steps 1-6), :func:`image_rectangle_features` and
:func:`image_symmetric_inputs` (one image, steps 1-9: the search's network inputs). All of them
build the per-image :func:`~bnsae.features.steps.image_channels` once (the one-image entry
points keep the last image's, keyed by a SHA-1 of its bytes, so the search's batches share it)
and run :func:`~bnsae.features.steps.extract_chunk` (or, for the ``lenz`` preset,
:func:`~bnsae.features.lenz.extract_lenz`) on chunks of rectangles.

Threads: the feature code runs with one intra-op thread per thread, and chunks are spread over
``torch.get_num_threads()`` worker threads of the caller (``BNSAE_FEATURE_WORKERS`` overrides;
docs/decisions.md, "Features: one path", says why).
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch

from ..config import CHANNELS, FeatureConfig
from ._common import default_cfg, device_of
from .geometry import give_buffer
from .lenz import extract_lenz
from .steps import extract_chunk, image_channels
from .symmetries import PATCH_SYMMETRIES, transform_patch
from .whiten import (block_network_input, casewise_block_whiten, casewise_depth_whiten, FeatureWhitener,
                     to_network_input)

__all__ = ["RawFeatures", "raw_rectangle_features", "image_raw_features", "image_rectangle_features",
           "image_block_inputs", "map_window_blocks", "image_symmetric_inputs", "map_symmetric_inputs"]


@dataclass
class RawFeatures:
    """Per-rectangle features before whitening: ``x`` (N,7,S,S) float32 in channel order
    D (metres, outliers removed, mean removed), Y, U, V, Nx, Ny, Nz (crop frame);
    ``mask`` (N,7,S,S) float32 soft in [0, 1] (depth mask for D and normals,
    inside-rectangle mask for colour)."""
    x: torch.Tensor
    mask: torch.Tensor

    def flat(self):
        """(N, 7*S*S) views in the documented order (channel blocks, row-major; Lenz step 8)."""
        n = self.x.shape[0]
        return self.x.reshape(n, -1), self.mask.reshape(n, -1)


def _write_mask(mask: torch.Tensor, md: torch.Tensor, mc: torch.Tensor) -> None:
    """The 7-channel mask: depth mask for D, Nx, Ny, Nz, colour mask for Y, U, V."""
    mask[:, 0] = md
    mask[:, 1:4] = mc[:, None]
    mask[:, 4:7] = md[:, None]


def _rects_tensor(rects, device) -> torch.Tensor:
    return torch.as_tensor(np.asarray(rects, dtype=np.float32).reshape(-1, 4, 2), device=device)


# --------------------------------------------------------------------------- threads and chunks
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


_POOL = None
_POOL_LOCK = threading.Lock()
_LOCAL = threading.local()


def _init_worker() -> None:
    # each worker runs its chunks with one intra-op thread (OpenMP and MKL settings are
    # per thread); torch.set_num_threads also sets the process default, which
    # _feature_threads restores in the calling thread afterwards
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


def _run_chunks(atlas, has_o3d, rects, image_index, cfg, chunk, consume, x_out=None, workers: int = 1, block=None,
                spans=None):
    """Steps 2-6 for ``rects`` ``chunk`` at a time: each chunk's features go to
    ``x_out[i0:i1]`` (or a per-thread scratch buffer when ``x_out`` is None), then
    ``consume(i0, i1, x_chunk, md, mc)`` is called (it writes disjoint rows).

    With ``workers > 1`` and several chunks, chunks run in parallel on a pool of that many
    worker threads, each with one intra-op thread (chunk-level parallelism: most ops here are
    small, and ``grid_sample`` parallelises only over its batch of 1; torch's own 2-thread
    intra-op parallelism was 2-10x slower on a loaded 2-core machine, docs/decisions.md).
    ``block``: every rectangle's crop lies inside it (:func:`~bnsae.features.steps.extract_chunk`);
    ``spans``: the chunks as ``(i0, i1, block)`` instead (chunks of windows of different blocks)."""
    N = rects.shape[0]
    chunk = max(int(chunk), 1)
    S = cfg.size
    dev = atlas.tensor.device
    if spans is None:
        spans = [(i0, min(N, i0 + chunk), block) for i0 in range(0, N, chunk)]

    def run(span):
        i0, i1, block = span
        if x_out is not None:
            xc = x_out[i0:i1]
        else:
            buf = getattr(_LOCAL, "scratch", None)
            if buf is None or buf.shape[0] < i1 - i0 or buf.device != dev or buf.shape[-1] != S:
                buf = _LOCAL.scratch = torch.empty((i1 - i0, 7, S, S), device=dev)
            xc = buf[:i1 - i0]
        with torch.no_grad():
            if cfg.preset == "lenz":                                  # Lenz's own steps 2-6
                md, mc = extract_lenz(atlas.level0, rects[i0:i1], image_index[i0:i1], cfg, xc)
            else:
                md, mc = extract_chunk(atlas, has_o3d, rects[i0:i1], image_index[i0:i1], cfg, xc, block)
            consume(i0, i1, xc, md, mc)

    nw = _workers(len(spans), workers) if dev.type == "cpu" else 1
    if nw <= 1:
        for sp in spans:
            run(sp)
    else:
        list(_worker_pool(nw).map(run, spans))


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


# --------------------------------------------------------------------------- entry points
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
    cfg = default_cfg(cfg)
    device = device_of(device)
    rects = torch.as_tensor(np.asarray(rects, dtype=np.float32) if not torch.is_tensor(rects) else rects)
    rects = rects.to(device=device, dtype=torch.float32).reshape(-1, 4, 2)
    image_index = torch.as_tensor(image_index).to(device=device, dtype=torch.long).reshape(-1)
    if image_index.numel() != rects.shape[0]:
        raise ValueError(f"image_index has {image_index.numel()} entries for {rects.shape[0]} rectangles")
    if torch.isnan(rects).any():
        raise ValueError("rectangles with NaN vertices must be dropped before feature extraction (Lenz step 2)")
    with torch.no_grad(), _feature_threads() as workers:
        atlas, has_o3d = image_channels(rgb, depth, cfg, points, device)
        if image_index.numel() and (image_index.min() < 0 or image_index.max() >= atlas.B):
            raise ValueError("image_index out of range")
        out = _raw_from_atlas(atlas, has_o3d, rects, image_index, cfg, chunk, workers)
        give_buffer(atlas.blocks)
    return out


_ATLAS_CACHE: dict = {}
_ATLAS_LOCK = threading.Lock()


def _host_array(a) -> np.ndarray:
    return a.detach().cpu().numpy() if torch.is_tensor(a) else np.asarray(a)


def _image_atlas_cached(rgb, depth, cfg: FeatureConfig, points, device):
    """:func:`~bnsae.features.steps.image_channels` of one image, reusing the last result when
    the image content (the rgb and depth arrays, compared byte for byte with a copy kept of
    the last ones: cheaper than hashing them), ``cfg`` and device are the same (one entry;
    not used with point clouds)."""
    if points is not None:
        return image_channels(rgb, depth, cfg, [points], device)
    r, d = _host_array(rgb), None if depth is None else _host_array(depth)
    with _ATLAS_LOCK:
        hit = _ATLAS_CACHE.get("last")
    if hit is not None and hit[2] == cfg and hit[3] == str(device) and _same(hit[0], r) and _same(hit[1], d):
        return hit[4]
    res = image_channels(rgb, depth, cfg, None, device)
    with _ATLAS_LOCK:
        _ATLAS_CACHE["last"] = (r.copy(), None if d is None else d.copy(), cfg, str(device), res)
    return res


def _same(kept, a) -> bool:
    """Whether array ``a`` has the shape, dtype and bytes of ``kept`` (both None counts)."""
    if kept is None or a is None:
        return kept is None and a is None
    if kept.shape != a.shape or kept.dtype != a.dtype:
        return False
    return np.array_equal(kept.view(np.uint8), np.ascontiguousarray(a).view(np.uint8))


def image_raw_features(rgb, depth, rects, cfg: FeatureConfig | None = None, device=None, points=None,
                       chunk: int = 1024) -> RawFeatures:
    """:func:`raw_rectangle_features` (Lenz steps 1-6) for many rectangles of *one* image,
    sharing the per-image work (YUV, table surface, mip levels) with
    :func:`image_rectangle_features`' one-image cache: the search's rerank extracts its
    windows' raw features from the image it has just scored without redoing that work."""
    cfg = default_cfg(cfg)
    device = device_of(device)
    rects = _rects_tensor(rects, device)
    N = rects.shape[0]
    if N == 0:
        x = torch.empty((0, 7, cfg.size, cfg.size), device=device)
        return RawFeatures(x, torch.empty_like(x))
    with torch.no_grad(), _feature_threads() as workers:
        atlas, has_o3d = _image_atlas_cached(rgb, depth, cfg, points, device)
        return _raw_from_atlas(atlas, has_o3d, rects, torch.zeros(N, dtype=torch.long, device=device), cfg, chunk,
                               workers)


def image_rectangle_features(rgb, depth, rects, whitener: FeatureWhitener, cfg: FeatureConfig | None = None,
                             device=None, points=None, chunk: int = 1024,
                             out: torch.Tensor | None = None) -> torch.Tensor:
    """Network input (N,4032) float32 torch tensor on ``device`` for many rectangles of one
    image (steps 1-9, training statistics from ``whitener``), e.g. detection candidates.

    Per chunk of raw features (:func:`~bnsae.features.steps.extract_chunk`, in parallel over
    ``torch.get_num_threads()`` worker threads): :func:`~bnsae.features.whiten.casewise_depth_whiten`
    in place, then :func:`~bnsae.features.whiten.to_network_input`, the training path's steps 7-9:
    the result equals ``to_network_input(casewise_depth_whiten(x, m), m, whitener)`` of
    :func:`raw_rectangle_features` exactly. The per-image work is kept for the next call with the
    same image content. ``out``: write into this (N,4032) tensor instead of a new one (the search
    reuses one buffer for all its batches: fresh pages cost more than the whitening that fills them)."""
    cfg = default_cfg(cfg)
    device = device_of(device)
    rects = _rects_tensor(rects, device)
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
    whitener._check()
    index = torch.zeros(N, dtype=torch.long, device=device)

    def consume(i0, i1, xc, md, mc):
        casewise_depth_whiten(xc, (md, mc), cfg, out=xc)            # step 7, per rectangle, in the scratch chunk
        to_network_input(xc, (md, mc), whitener, cfg, out=out[i0:i1])

    with _feature_threads() as workers:
        atlas, has_o3d = _image_atlas_cached(rgb, depth, cfg, points, device)
        _run_chunks(atlas, has_o3d, rects, index, cfg, chunk, consume, None, workers)
    return out


def image_block_inputs(rgb, depth, rects, whiteners, block, cfg: FeatureConfig | None = None, device=None,
                       points=None, chunk: int = 1024, outs=None) -> list:
    """The network inputs of many rectangles of one image restricted to one crop block
    (:func:`~bnsae.features.whiten.block_network_input`), one (N, 7*r*c) tensor per whitener of
    ``whiteners``: the columns :func:`~bnsae.features.whiten.block_columns` of
    :func:`image_rectangle_features` (up to float32 rounding: the block's statistics are summed over
    its rows), and all its non-zero columns, when every rectangle's crop lies inside
    ``block = (i0, i1, j0, j1)`` (:func:`~bnsae.features.geometry.crop_blocks`). Steps 1-7 run once
    for all whiteners. ``outs``: one buffer per whitener."""
    cfg = default_cfg(cfg)
    device = device_of(device)
    rects = _rects_tensor(rects, device)
    i0, i1, j0, j1 = (int(v) for v in block)
    N, cols = rects.shape[0], len(CHANNELS) * (i1 - i0) * (j1 - j0)
    if outs is None:
        outs = [torch.empty((N, cols), device=device) for _ in whiteners]
    for o in outs:
        if tuple(o.shape) != (N, cols) or o.dtype != torch.float32 or not o.is_contiguous():
            raise ValueError(f"outs must be contiguous float32 tensors of shape {(N, cols)}, not "
                             f"{o.dtype} {tuple(o.shape)}")
    if N == 0:
        return outs

    def consume(a, b, blk, inputs):
        for x, o in zip(inputs, outs):
            o[a:b] = x

    map_window_blocks(rgb, depth, rects, np.tile(np.array([i0, i1, j0, j1]), (N, 1)), whiteners, consume, cfg,
                      device, points, chunk)
    return outs


def map_window_blocks(rgb, depth, rects, blocks, whiteners, consume, cfg: FeatureConfig | None = None, device=None,
                      points=None, chunk: int = 1024) -> None:
    """Lenz steps 1-9 of many rectangles of one image, each restricted to its crop block
    (``blocks`` (N, 4), :func:`~bnsae.features.geometry.crop_blocks`), handed to
    ``consume(i0, i1, block, inputs)`` chunk by chunk: rectangles ``i0:i1`` (consecutive, one
    block; ``rects`` must be sorted by block) and ``inputs``, one (i1 - i0, 7*r*c) tensor per
    whitener of ``whiteners`` (:func:`~bnsae.features.whiten.block_network_input`, valid during the
    call only). Steps 1-7 run once for all whiteners. The chunks run in parallel over the worker
    threads (each with one intra-op thread), ``consume`` included, so the search scores each chunk
    where its features were made; ``consume`` must write disjoint rows only."""
    cfg = default_cfg(cfg)
    device = device_of(device)
    rects = _rects_tensor(rects, device)
    N = rects.shape[0]
    if N == 0:
        return
    blocks = np.asarray(blocks, dtype=np.int64).reshape(N, 4)
    for w in whiteners:
        w._check()
    chunk = max(int(chunk), 1)
    change = np.nonzero(np.any(blocks[1:] != blocks[:-1], axis=1))[0] + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [N]])
    spans = [(a, min(a + chunk, e), tuple(int(v) for v in blocks[a]))
             for s0, e in zip(starts, ends) for a in range(int(s0), int(e), chunk)]
    if len({sp[2] for sp in spans}) != len(starts):
        raise ValueError("map_window_blocks: rects must be sorted by block (each block in one run)")
    index = torch.zeros(N, dtype=torch.long, device=device)
    S = cfg.size
    blk_of = {sp[0]: sp[2] for sp in spans}

    def run(a, b, xc, md, mc):
        blk = blk_of[a]
        cropped = tuple(md.shape[1:]) != (S, S)                     # extract_chunk's block path: the block only
        if cropped:
            xc = xc[:, :, blk[0]:blk[1], blk[2]:blk[3]]
            casewise_block_whiten(xc[:, 0], md, cfg)               # step 7, per rectangle, in place
        else:
            casewise_depth_whiten(xc, (md, mc), cfg, out=xc)
        cols = len(CHANNELS) * (blk[1] - blk[0]) * (blk[3] - blk[2])
        bufs = getattr(_LOCAL, "block_inputs", None)
        if bufs is None or len(bufs) < len(whiteners) or bufs[0].numel() < chunk * len(CHANNELS) * S * S \
                or bufs[0].device != xc.device:
            bufs = _LOCAL.block_inputs = [torch.empty(chunk * len(CHANNELS) * S * S, device=xc.device)
                                          for _ in whiteners]
        inputs = [block_network_input(xc, (md, mc), w, blk, cfg, out=buf[:(b - a) * cols].view(b - a, cols),
                                      cropped=cropped) for w, buf in zip(whiteners, bufs)]
        consume(a, b, blk, inputs)

    with _feature_threads() as workers:
        atlas, has_o3d = _image_atlas_cached(rgb, depth, cfg, points, device)
        _run_chunks(atlas, has_o3d, rects, index, cfg, chunk, run, None, workers, spans=spans)


def image_symmetric_inputs(rgb, depth, rects, whitener: FeatureWhitener, cfg: FeatureConfig | None = None,
                           device=None, points=None) -> torch.Tensor:
    """Network inputs (4N,4032) of many rectangles of one image and of their patches'
    three symmetries, stacked as [patch; ``"mirror-cols"``; ``"mirror-rows"``;
    ``"half-turn"``] (:data:`~bnsae.features.symmetries.PATCH_SYMMETRIES`) from one extraction of
    steps 1-6 (sharing :func:`image_rectangle_features`' one-image cache): the case-wise
    whitened features, each view of :func:`~bnsae.features.symmetries.transform_patch`, and
    :func:`~bnsae.features.whiten.to_network_input`; used by the search's rerank
    (:func:`map_symmetric_inputs`, chunk by chunk)."""
    cfg = default_cfg(cfg)
    device = device_of(device)
    N, D = np.asarray(rects).reshape(-1, 4, 2).shape[0], len(CHANNELS) * cfg.size ** 2
    out = torch.empty((4, N, D), device=device)

    def consume(a, b, views):
        out[:, a:b] = views.view(4, b - a, D)
    map_symmetric_inputs(rgb, depth, rects, whitener, consume, cfg, device, points)
    return out.view(4 * N, D)


def map_symmetric_inputs(rgb, depth, rects, whitener: FeatureWhitener, consume, cfg: FeatureConfig | None = None,
                         device=None, points=None, chunk: int = 1024) -> None:
    """:func:`image_symmetric_inputs` chunk by chunk: ``consume(i0, i1, views)`` gets the
    (4 (i1 - i0), 4032) inputs [patch; mirrors; half turn] of rectangles ``i0:i1`` (valid during the
    call only). The chunks (at most ``chunk``, and split so that every worker thread gets one) run
    in parallel over the worker threads, ``consume`` included (the search's rerank scores each
    chunk there, one intra-op thread each); ``consume`` must write disjoint rows only."""
    cfg = default_cfg(cfg)
    device = device_of(device)
    rects = _rects_tensor(rects, device)
    N, S = rects.shape[0], cfg.size
    if N == 0:
        return
    whitener._check()
    D = len(CHANNELS) * S * S

    def run(a, b, xc, md, mc):
        n = b - a
        bufs = getattr(_LOCAL, "symmetric", None)
        if bufs is None or bufs[0].numel() < n * D * 4 or bufs[0].device != xc.device:
            bufs = _LOCAL.symmetric = (torch.empty(4 * n * D, device=xc.device), torch.empty(n * D, device=xc.device))
        out = bufs[0][:4 * n * D].view(4 * n, D)
        mask = bufs[1][:n * D].view(n, 7, S, S)
        _write_mask(mask, md, mc)
        x, m = xc.reshape(n, -1), mask.view(n, -1)
        xw = casewise_depth_whiten(x, m, cfg, out=x)            # in place; commutes with the flips
        for k, kind in enumerate((None, *PATCH_SYMMETRIES)):     # each view straight into its rows of out
            xv, mv = (xw, m) if kind is None else transform_patch(xw, m, kind, cfg)
            mv = mv.view(n, len(CHANNELS), S * S)
            to_network_input(xv, (mv[:, 0], mv[:, 1]), whitener, cfg, out=out[k * n:(k + 1) * n])
        consume(a, b, out)

    with torch.no_grad(), _feature_threads() as workers:
        atlas, has_o3d = _image_atlas_cached(rgb, depth, cfg, points, device)
        per = max(1, min(int(chunk), -(-N // max(_workers(N, workers), 1))))
        _run_chunks(atlas, has_o3d, rects, torch.zeros(N, dtype=torch.long, device=device), cfg, per, run, None,
                    workers)
