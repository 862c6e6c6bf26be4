"""Unlabelled search windows for the two autoencoders' pretraining (docs/decisions.md,
"Unlabelled pretraining").

Algorithm 1's first stages are unsupervised: layer 1 (Lenz's sparse autoencoder with the
multimodal group penalty) and the second layer (BN-SAE, eqs. (5)-(10), or a plain SAE) learn
from the inputs alone; labels enter at step 6, the softmax. The labelled rectangles of a
small sample are few, while the search shows each image thousands of windows. With
``TrainConfig.unlabelled_per_image = K`` (0, the paper's training, by default), ``K`` of
each training image's search windows (:func:`bnsae.detection.search_windows` in its object
mask, the candidates :func:`bnsae.mining.search_labels` gives), drawn uniformly at random
without replacement under a seed and the image id, join those two stages without labels, as
network inputs under the whitener of the labelled rows (:class:`bnsae.estimators.NetworkEstimator`,
``unlabelled``). Only the images a model trains on give windows: a held-out fold's images
never do.

:func:`unlabelled_pool` computes the windows' features (Lenz steps 1-7) for every image
once, cached (kind ``"features"``); :func:`for_images` takes a fold's rows of it.
"""
from __future__ import annotations

import numpy as np
from tqdm.auto import tqdm

from . import config
from .cache import cached, key_hash, make_key
from .data.cornell import root_fingerprint
from .features import FeatureSet, rectangles_features
from .mining import search_labels

UNLABELLED = -1      # the label column of an unlabelled window
_POOLS: dict = {}    # cache key hash -> the pool last read or built in this process


def draw_windows(n_windows: int, per_image: int, seed: int, image_id: int) -> np.ndarray:
    """Indices (sorted) of the ``min(per_image, n_windows)`` windows drawn from an image's
    ``n_windows`` candidates: uniform without replacement, the same under the same seed and
    image whatever other images are drawn."""
    if per_image <= 0 or n_windows <= 0:
        return np.zeros(0, np.int64)
    rng = np.random.default_rng([int(seed), int(image_id)])
    return np.sort(rng.choice(n_windows, size=min(per_image, n_windows), replace=False)).astype(np.int64)


def unlabelled_pool(ds, per_image: int, prof=None, seed: int = 0, progress: bool = True,
                    chunk_images: int = 4) -> FeatureSet:
    """``per_image`` random search windows of every image of ``ds`` with depth, as a
    :class:`~bnsae.features.FeatureSet` (``y`` = :data:`UNLABELLED`, ``rect_index`` the
    window's index among the image's candidates, ``rects`` the windows). Images without
    depth have no rows and are counted in ``skipped``. Cached per data, search and feature
    configs, ``per_image`` and ``seed``, and the last pool kept in memory for the process: every
    fold and method of an ablation takes its rows from the one pool."""
    prof = config.profile(prof)
    key = make_key("features", kind="unlabelled-windows", root=str(ds.root), fingerprint=root_fingerprint(ds.root),
                   search=config.as_dict(prof.search), cfg=config.as_dict(prof.features), per_image=int(per_image),
                   seed=int(seed))
    h = key_hash(key)
    if h not in _POOLS:
        _POOLS.clear()                              # one pool kept: K = 200 windows an image is ~400 MB
        _POOLS[h] = cached("features", key, "npz",
                           build=lambda: _pool(ds, per_image, prof, seed, progress, chunk_images),
                           save=lambda fs, tmp: fs._save(tmp), load=FeatureSet._load)
    return _POOLS[h]


def _pool(ds, per_image, prof, seed, progress, chunk_images) -> FeatureSet:
    recs = [r for r in ds.records if r.has_depth]
    skipped = [int(r.image_id) for r in ds.records if not r.has_depth]
    drawn = {}
    for rec in tqdm(recs, desc="unlabelled windows", unit="img", disable=not progress):
        rects = search_labels(ds, rec, prof).rects
        pick = draw_windows(len(rects), per_image, seed, rec.image_id)
        if len(pick):
            drawn[int(rec.image_id)] = (pick, np.asarray(rects[pick], np.float32))
    x, mask = rectangles_features(ds, {i: r for i, (_, r) in drawn.items()}, prof.features,
                                  chunk_images=chunk_images)
    obj = {int(r.image_id): -1 if r.object_id is None else int(r.object_id) for r in recs}
    ids = np.concatenate([np.full(len(p), i, np.int64) for i, (p, _) in drawn.items()] or [np.zeros(0, np.int64)])
    return FeatureSet(
        x=x, mask=mask, y=np.full(len(ids), UNLABELLED, np.int64), image_ids=ids,
        object_ids=np.array([obj[i] for i in ids], np.int64),
        rect_index=np.concatenate([p for p, _ in drawn.values()] or [np.zeros(0, np.int64)]),
        rects=np.concatenate([r for _, r in drawn.values()] or [np.zeros((0, 4, 2), np.float32)]),
        skipped=len(skipped), skipped_ids=np.asarray(skipped, np.int64))


def for_images(pool: FeatureSet, image_ids) -> FeatureSet:
    """The rows of ``pool`` whose image is one of ``image_ids`` (a fold's training images)."""
    return pool.subset(np.flatnonzero(np.isin(pool.image_ids, np.asarray(list(image_ids), np.int64))))


def unlabelled_rows(ds, train_image_ids, prof=None, seed: int = 0, progress: bool = False) -> FeatureSet | None:
    """What a model trained on ``train_image_ids`` pretrains on besides its labelled rows under
    ``prof`` (``TrainConfig.unlabelled_per_image``): None where that is 0."""
    prof = config.profile(prof)
    k = prof.train.unlabelled_per_image
    if k <= 0:
        return None
    return for_images(unlabelled_pool(ds, k, prof, seed, progress), train_image_ids)
