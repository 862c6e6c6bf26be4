"""Features of a whole dataset (Lenz steps 1-7), cached: :func:`dataset_features` -> :class:`FeatureSet`.

Images are read a few at a time and each batch goes through
:func:`~bnsae.features.extract.raw_rectangle_features` (steps 1-6) and
:func:`~bnsae.features.whiten.casewise_depth_whiten` (step 7, per rectangle); the training-set
whitening and mask rescaling (steps 7-9) come later, from the training rows only
(:func:`~bnsae.features.whiten.prepare_inputs`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from .. import config
from ..cache import cached, make_key
from ..config import CHANNELS, FeatureConfig
from ..data.cornell import root_fingerprint
from ._common import default_cfg, device_of
from .extract import raw_rectangle_features
from .whiten import casewise_depth_whiten

__all__ = ["FeatureSet", "dataset_features", "rectangles_features"]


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
    """Steps 1-7 (up to case-wise depth whitening; 1-6 with ``raw_only``) for ``chunk`` =
    [(record, depth, rects (K,4,2))] in one batched pass: ``(x, mask)`` numpy (sum K, 4032) in
    chunk order."""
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


def _computed(*args) -> FeatureSet:
    """:func:`_compute_dataset`, looked up on the package at call time: a test replaces
    ``bnsae.features._compute_dataset`` to prove a run reads its features from the cache
    (tests/test_reproduce_roots.py)."""
    return sys.modules[__package__]._compute_dataset(*args)


def dataset_features(ds, cfg: FeatureConfig | None = None, device=None, cache: bool = True,
                     progress: bool = True, chunk_images: int = 4, raw: bool = False) -> FeatureSet:
    """Features of every usable rectangle of a :class:`~bnsae.data.cornell.CornellDataset`
    (Lenz steps 1-7, up to the case-wise depth whitening), in ``ds.rectangles()`` order.

    Images are loaded ``chunk_images`` at a time, each chunk in one batched pass.
    Images without depth are skipped and counted in ``FeatureSet.skipped``.
    Cached under ``cache_dir()/features`` keyed by the dataset root, a
    fingerprint of its files (names, sizes and contents, :func:`~bnsae.data.cornell.root_fingerprint`), the image ids and ``cfg``
    (its ``preset`` included). ``raw``: steps 1-6 only (depth not case-wise whitened),
    as ``python -m bnsae features --raw`` writes them.
    """
    cfg = default_cfg(cfg)
    device = device_of(device)
    if not cache:
        return _computed(ds, cfg, device, progress, chunk_images, raw)
    root = Path(ds.root).resolve()
    ids = ",".join(str(int(r.image_id)) for r in ds.records)
    key = make_key("features", root=str(root), fingerprint=root_fingerprint(root),
                   images=hashlib.sha256(ids.encode()).hexdigest()[:16], cfg=config.as_dict(cfg),
                   **({"raw": True} if raw else {}))
    return cached("features", key, "npz",
                  build=lambda: _computed(ds, cfg, device, progress, chunk_images, raw),
                  save=lambda fs, tmp: fs._save(tmp), load=FeatureSet._load)




def rectangles_features(ds, rects_by_image: dict, cfg: FeatureConfig | None = None, device=None,
                        chunk_images: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Lenz steps 1-7 (up to case-wise depth whitening) for arbitrary rectangles of some
    images of ``ds``: ``rects_by_image`` maps image id -> (K, 4, 2). Returns ``(x, mask)``
    (sum K, 4032) in the dict's order, as :func:`dataset_features` computes them for the
    labelled rectangles. Images without depth raise (the caller chose them)."""
    cfg = default_cfg(cfg)
    device = device_of(device)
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
