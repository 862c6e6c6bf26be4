"""Unlabelled pretraining (bnsae.unlabelled, TrainConfig.unlabelled_per_image): the windows
drawn, the rows each stage of Algorithm 1 sees, and the cache keys of configs that do not use it."""
import dataclasses

import numpy as np
import pytest
import torch

from bnsae import config
from bnsae import training as T
from bnsae.data.cornell import load_dataset
from bnsae.estimators import NetworkEstimator
from bnsae.experiments.recognition import load_study, unlabelled_of
from bnsae.mining import search_labels
from bnsae.unlabelled import UNLABELLED, draw_windows, for_images, unlabelled_pool

from test_symmetry import _featureset, _tiny


def test_windows_are_drawn_without_replacement_per_seed_and_image():
    a = draw_windows(1000, 50, seed=0, image_id=7)
    assert len(a) == 50 and len(np.unique(a)) == 50 and a.min() >= 0 and a.max() < 1000
    assert np.all(np.diff(a) > 0)                                            # sorted
    np.testing.assert_array_equal(a, draw_windows(1000, 50, seed=0, image_id=7))
    assert not np.array_equal(a, draw_windows(1000, 50, seed=0, image_id=8))
    assert not np.array_equal(a, draw_windows(1000, 50, seed=1, image_id=7))
    np.testing.assert_array_equal(draw_windows(30, 50, 0, 7), np.arange(30))   # fewer candidates: all
    assert len(draw_windows(30, 0, 0, 7)) == 0 and len(draw_windows(0, 50, 0, 7)) == 0


def test_unset_field_stays_out_of_keys_until_it_is_set():
    paper = config.profile("paper")
    assert paper.train.unlabelled_per_image == 0
    assert "unlabelled_per_image" not in config.as_dict(paper)["train"]
    assert "unlabelled_per_image" not in T.train_key(paper.train)
    on = dataclasses.replace(paper, train=dataclasses.replace(paper.train, unlabelled_per_image=50))
    assert config.as_dict(on)["train"]["unlabelled_per_image"] == 50
    assert T.train_key(on.train) != T.train_key(paper.train)
    # recognition keys leave the search out, unless the unlabelled windows come from it
    assert "search" not in config.recognition_key(paper) and "search" in config.recognition_key(on)


def test_pretraining_rows_are_the_labelled_then_the_unlabelled():
    x, m = np.ones((3, 4), np.float32), np.full((3, 4), 0.5, np.float32)
    xu, mu = np.zeros((2, 4), np.float32), np.ones((2, 4), np.float32)
    plain = T.TrainData(x, m, np.array([0, 1, 1]))
    with_u = T.TrainData(x, m, np.array([0, 1, 1]), x_unlabelled=xu, mask_unlabelled=mu)
    assert plain.pretraining_rows()[0] is x
    px, pm = with_u.pretraining_rows()
    np.testing.assert_array_equal(px, np.concatenate([x, xu]))
    np.testing.assert_array_equal(pm, np.concatenate([m, mu]))
    assert with_u.fingerprint() != plain.fingerprint()
    assert plain.fingerprint() == T.data_fingerprint(x, m, np.array([0, 1, 1]), None, None, None, None)
    tx, tm = with_u.to("cpu").pretraining_rows()
    assert torch.is_tensor(tx) and tx.shape == (5, 4) and tm.dtype == torch.float32


def _rows_seen(monkeypatch, stage: str, arg: int, seen: dict):
    """Wrap ``bnsae.training.<stage>`` to record the rows of its ``arg``-th argument."""
    real = getattr(T, stage)

    def wrapped(*a, **k):
        seen[stage] = a[arg].shape[0]
        return real(*a, **k)
    monkeypatch.setattr(T, stage, wrapped)


@pytest.mark.usefixtures("one_torch_thread")
def test_only_the_autoencoders_see_the_unlabelled_rows(monkeypatch):
    fs = _featureset(40)
    windows = dataclasses.replace(_featureset(24, seed=9), y=np.full(24, UNLABELLED, np.int64))
    prof = _tiny(False, False)
    seen = {}
    for stage, arg in (("pretrain_layer1", 1), ("pretrain_layer2", 1), ("fit_softmax", 1)):
        _rows_seen(monkeypatch, stage, arg, seen)
    est = NetworkEstimator("sae+bnsae", prof, seed=0, device="cpu", cache=False, unlabelled=windows).fit(fs)
    assert seen == {"pretrain_layer1": 64, "pretrain_layer2": 64, "fit_softmax": 40}
    assert est.result_.config["n_train"] == 40 and est.result_.config["n_unlabelled"] == 24
    plain = NetworkEstimator("sae+bnsae", prof, seed=0, device="cpu", cache=False).fit(fs)
    assert plain.result_.config["n_unlabelled"] == 0
    w1 = lambda e: e.model_.layer1.state_dict()
    assert any(not torch.equal(w1(est)[k], w1(plain)[k]) for k in w1(plain))     # the windows changed layer 1
    # with the symmetries in training the unlabelled rows are copied as the labelled ones are
    sym = dataclasses.replace(prof, train=dataclasses.replace(prof.train, symmetry_train=True))
    data = T.with_symmetries(T.TrainData(fs.x, fs.mask, fs.y, x_unlabelled=windows.x,
                                         mask_unlabelled=windows.mask), sym.train, sym.features)
    assert data.x.shape[0] == 160 and data.x_unlabelled.shape[0] == 96


def test_pool_draws_each_images_windows_and_a_fold_takes_its_images(synth_root):
    prof = config.profile("ci")
    ds = load_dataset(synth_root)
    pool = unlabelled_pool(ds, 5, prof, seed=0, progress=False)
    usable = [r for r in ds.records if r.has_depth]
    assert set(pool.image_ids) <= {int(r.image_id) for r in usable} and pool.skipped == len(ds.records) - len(usable)
    assert (pool.y == UNLABELLED).all() and pool.x.shape == pool.mask.shape == (len(pool), 4032)
    rec = usable[0]
    cand = search_labels(ds, rec, prof).rects
    rows = pool.image_ids == rec.image_id
    np.testing.assert_array_equal(pool.rect_index[rows], draw_windows(len(cand), 5, 0, rec.image_id))
    np.testing.assert_allclose(pool.rects[rows], cand[pool.rect_index[rows]], atol=1e-4)
    assert np.bincount(pool.image_ids).max() <= 5
    again = unlabelled_pool(ds, 5, prof, seed=0, progress=False)                  # from memory: read once
    assert again is pool
    np.testing.assert_array_equal(again.x, pool.x)
    fold = for_images(pool, [rec.image_id])
    assert set(fold.image_ids) == {rec.image_id} and len(fold) == rows.sum()
    # a recognition fold pretrains on its training images' windows only, and none when off
    study = load_study(synth_root, prof, progress=False)
    assert unlabelled_of(study, np.arange(len(study.y))) is None
    on = dataclasses.replace(study, prof=dataclasses.replace(prof, train=dataclasses.replace(
        prof.train, unlabelled_per_image=5)), _cache={})
    train_idx = np.flatnonzero(study.features.image_ids == rec.image_id)
    got = unlabelled_of(on, train_idx)
    assert set(got.image_ids) == {rec.image_id} and len(got) == rows.sum()


def test_ablation_profiles_change_only_the_window_count():
    from bnsae.experiments.noise_floor import unlabelled_profiles
    prof = config.profile("ci")
    got = unlabelled_profiles(prof, [0, 50])
    assert list(got) == ["unlabelled 0", "unlabelled 50"]
    assert got["unlabelled 0"] == prof
    assert got["unlabelled 50"] == dataclasses.replace(prof, train=dataclasses.replace(prof.train,
                                                                                      unlabelled_per_image=50))
