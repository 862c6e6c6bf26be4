"""Splits: determinism, disjointness, stratification, groups never span folds."""
import numpy as np
import pandas as pd
import pytest

from bnsae.data.splits import group_column, kfold_indices, rectangle_split


def test_rectangle_split_stratified_and_deterministic():
    y = np.array([1] * 500 + [0] * 300)
    tr, te = rectangle_split(y, 0.2, seed=4)
    tr2, te2 = rectangle_split(y, 0.2, seed=4)
    assert np.array_equal(te, te2) and np.array_equal(tr, tr2)
    assert not np.intersect1d(tr, te).size and len(tr) + len(te) == len(y)
    assert (y[te] == 1).sum() == 100 and (y[te] == 0).sum() == 60
    assert not np.array_equal(te, rectangle_split(y, 0.2, seed=5)[1])


def test_paper_split_sizes():
    """7908 rectangles -> 6326 / 1582 as in the paper (up to stratification rounding)."""
    y = np.r_[np.ones(5110), np.zeros(2798)]
    tr, te = rectangle_split(y, 0.2, seed=0)
    assert abs(len(te) - 1582) <= 1 and len(tr) + len(te) == 7908


def test_kfold_groups_disjoint():
    groups = np.repeat(np.arange(23), 7)
    folds = kfold_indices(groups, 5, seed=1)
    seen = np.zeros(len(groups), int)
    for tr, te in folds:
        assert not set(groups[tr]) & set(groups[te])      # no image in two folds
        seen[te] += 1
    assert (seen == 1).all()
    sizes = [len(set(groups[te])) for _, te in folds]
    assert max(sizes) - min(sizes) <= 1
    again = kfold_indices(groups, 5, seed=1)
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(folds, again))


def test_kfold_errors_and_group_column():
    with pytest.raises(ValueError, match="cannot fill"):
        kfold_indices([1, 1, 2], 3)
    t = pd.DataFrame({"image_id": [1, 2], "object_id": [5, None]})
    assert group_column(t, "image").tolist() == [1, 2]
    with pytest.raises(ValueError, match="object ids"):
        group_column(t, "object")
