"""Train/test splits, deterministic under a seed.

* :func:`rectangle_split`: the paper's random split at rectangle level (6326 /
  1582 of 7908 rectangles, i.e. 20% test), stratified by label as Lenz's code
  does.
* :func:`kfold_indices`: k-fold cross-validation over *groups*: image-wise
  (groups = image ids: all rectangles of an image in one fold) or object-wise
  (groups = object ids: all images of an object in one fold), Lenz et al.'s two
  protocols.
"""
from __future__ import annotations

import numpy as np


def rectangle_split(labels, test_fraction: float = 0.2, seed: int = 0):
    """``(train_idx, test_idx)``: a random split stratified by label."""
    labels = np.asarray(labels)
    if not 0 < test_fraction < 1:
        raise ValueError(f"test_fraction must lie in (0, 1), got {test_fraction}")
    rng = np.random.default_rng(seed)
    test = []
    for c in np.unique(labels):
        idx = np.flatnonzero(labels == c)
        rng.shuffle(idx)
        test.append(idx[: int(round(test_fraction * len(idx)))])
    test = np.sort(np.concatenate(test)) if test else np.zeros(0, int)
    train = np.setdiff1d(np.arange(len(labels)), test)
    return train, test


def kfold_indices(groups, k: int = 5, seed: int = 0):
    """``[(train_idx, test_idx), ...]`` for k folds; a group never spans two folds.

    Groups are shuffled (seeded) and dealt round-robin into folds, so fold
    sizes in groups differ by at most one.
    """
    groups = np.asarray(groups)
    uniq = np.unique(groups)
    if k < 2:
        raise ValueError(f"k must be at least 2, got {k}")
    if len(uniq) < k:
        raise ValueError(f"{len(uniq)} distinct groups cannot fill {k} folds")
    rng = np.random.default_rng(seed)
    order = rng.permutation(uniq)
    fold_of = {g: i % k for i, g in enumerate(order)}
    fold = np.array([fold_of[g] for g in groups])
    return [(np.flatnonzero(fold != f), np.flatnonzero(fold == f)) for f in range(k)]


def group_column(table, split: str):
    """The grouping column for ``split`` in ("image", "object") of a rectangle table."""
    if split == "image":
        return table["image_id"].to_numpy()
    if split == "object":
        col = table["object_id"]
        if col.isna().any():
            raise ValueError("object-wise folds need object ids for every image (z.txt)")
        return col.to_numpy()
    raise ValueError(f"split must be 'image' or 'object', not {split!r}")
