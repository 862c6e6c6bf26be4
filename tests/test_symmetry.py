"""The patch's symmetries as one mechanism (bnsae.features.symmetries, TrainConfig.symmetry_*):
the copies training adds, the whitener they need, the test-time mean of the networks."""
import dataclasses

import numpy as np
import pytest
import torch

from bnsae import config
from bnsae import training as T
from bnsae.config import CHANNELS
from bnsae.estimators import NetworkEstimator
from bnsae.features import FeatureSet, FeatureWhitener, prepare_inputs, to_network_input
from bnsae.features.symmetries import (PATCH_SYMMETRIES, check_symmetries, symmetric_copies, symmetric_mean,
                                       transform_patch)

S = 24
D = len(CHANNELS) * S * S


def _features(n=12, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, D)).astype(np.float32) + np.linspace(0, 2, D, dtype=np.float32)   # asymmetric mean
    mask = (rng.random((n, D)) > 0.2).astype(np.float32)
    return x, mask


def _featureset(n=40, seed=0):
    x, mask = _features(n, seed)
    y = (np.arange(n) % 2).astype(np.int64)
    x[y == 1, :576] += 1.5                           # a learnable depth difference
    return FeatureSet(x=x, mask=mask, y=y, image_ids=np.arange(n) // 4, object_ids=np.arange(n) // 8,
                      rect_index=np.arange(n) % 4, rects=np.zeros((n, 4, 2), np.float32))


def test_default_symmetries_are_the_patch_symmetries():
    tc = config.TrainConfig()
    assert check_symmetries(tc.symmetries) == PATCH_SYMMETRIES
    assert tc.symmetry_train and tc.symmetry_test
    with pytest.raises(ValueError, match="symmetries must be"):
        check_symmetries(("mirror-cols", "spin"))
    with pytest.raises(ValueError, match="symmetries must be"):
        check_symmetries(("half-turn", "half-turn"))


def test_symmetric_copies_are_the_rows_then_each_transform():
    x, m = _features(5)
    xs, ms = symmetric_copies(x, m)
    assert xs.shape == ms.shape == (20, D)
    np.testing.assert_array_equal(xs[:5], x)
    for j, k in enumerate(PATCH_SYMMETRIES, start=1):
        fx, fm = transform_patch(x, m, k)
        np.testing.assert_array_equal(xs[5 * j:5 * (j + 1)], fx)
        np.testing.assert_array_equal(ms[5 * j:5 * (j + 1)], fm)
    xt, mt = symmetric_copies(torch.as_tensor(x), torch.as_tensor(m), ("mirror-rows",))
    assert torch.is_tensor(xt) and xt.shape == (10, D)
    np.testing.assert_array_equal(xt.numpy()[5:], transform_patch(x, m, "mirror-rows")[0])
    # a mirror twice is the identity; the half turn is the two mirrors
    back, _ = transform_patch(*transform_patch(x, m, "mirror-cols"), "mirror-cols")
    np.testing.assert_array_equal(back, x)
    both, _ = transform_patch(*transform_patch(x, m, "mirror-cols"), "mirror-rows")
    np.testing.assert_array_equal(both, transform_patch(x, m, "half-turn")[0])


def test_symmetric_mean_is_the_mean_of_the_transformed_scores():
    x, m = _features(6)
    w = np.random.default_rng(1).normal(size=D).astype(np.float32)
    score = lambda a, b: (a * b) @ w                 # any per-row score
    expect = np.mean([score(x, m)] + [score(*transform_patch(x, m, k)) for k in PATCH_SYMMETRIES], axis=0)
    np.testing.assert_allclose(symmetric_mean(score, x, m), expect, rtol=1e-5)
    np.testing.assert_array_equal(symmetric_mean(score, x, m, ()), score(x, m))
    # a score that is itself symmetric (sum of |features|) is unchanged by the mean
    inv = lambda a, b: np.abs(a * b).sum(1)
    np.testing.assert_allclose(symmetric_mean(inv, x, m), inv(x, m), rtol=1e-5)


def test_whitener_fitted_on_the_copies_commutes_with_the_transforms():
    x, m = _features(30)
    cfg = config.FeatureConfig()
    w = FeatureWhitener(mask_threshold=cfg.mask_threshold).fit(*symmetric_copies(x, m))
    net = to_network_input(x, m, w, cfg)
    for k in PATCH_SYMMETRIES:
        fx, fm = transform_patch(x, m, k)
        np.testing.assert_allclose(to_network_input(fx, fm, w, cfg), transform_patch(net, fm, k)[0], atol=1e-5)
    # the whitener of the rows alone does not (the features' mean is not symmetric)
    w0 = FeatureWhitener(mask_threshold=cfg.mask_threshold).fit(x, m)
    fx, fm = transform_patch(x, m, "mirror-cols")
    assert not np.allclose(to_network_input(fx, fm, w0, cfg),
                           transform_patch(to_network_input(x, m, w0, cfg), fm, "mirror-cols")[0], atol=1e-3)


def test_with_symmetries_tiles_labels_and_leaves_held_out_sets():
    x, m = _features(4)
    y = np.array([1, 0, 0, 1])
    data = T.TrainData(x, m, y, x_test=x[:2], y_test=y[:2])
    tc = config.TrainConfig()
    out = T.with_symmetries(data, tc)
    assert out.x.shape == (16, D)
    np.testing.assert_array_equal(out.y, np.tile(y, 4))
    assert (out.y == 0).sum() == 8                      # negatives mirrored too, label 0
    np.testing.assert_array_equal(out.x[4:8], transform_patch(x, m, "mirror-cols")[0])
    assert out.x_test is data.x_test and out.y_test is data.y_test
    ty = T.with_symmetries(data.to("cpu"), tc)
    assert torch.is_tensor(ty.y) and ty.y.tolist() == np.tile(y, 4).tolist()
    # off, or no symmetries listed: the data itself
    assert T.with_symmetries(data, dataclasses.replace(tc, symmetry_train=False)) is data
    assert T.with_symmetries(data, dataclasses.replace(tc, symmetries=())) is data


def test_symmetry_test_is_not_part_of_the_model_key():
    tc = config.TrainConfig()
    assert T.train_key(tc) == T.train_key(dataclasses.replace(tc, symmetry_test=False))
    assert T.train_key(tc) != T.train_key(dataclasses.replace(tc, symmetry_train=False))
    assert "symmetry_test" in config.recognition_key(config.profile("ci"))["train"]     # predictions move


def _tiny(sym_train: bool, sym_test: bool):
    ci = config.profile("ci")
    small = dict(sae=dataclasses.replace(ci.sae, hidden=8), bnsae=dataclasses.replace(ci.bnsae, hidden=8),
                 plain_sae=dataclasses.replace(ci.plain_sae, hidden=8))
    tc = dataclasses.replace(ci.train, adam_epochs=2, adam_finetune_epochs=1, softmax_max_iters=30,
                             symmetry_train=sym_train, symmetry_test=sym_test)
    return dataclasses.replace(ci, train=tc, **small)


@pytest.mark.usefixtures("one_torch_thread")
def test_estimator_trains_on_the_copies_and_scores_by_their_mean_margin():
    fs = _featureset(40)
    test = _featureset(10, seed=5)
    est = NetworkEstimator("sae+bnsae", _tiny(True, True), seed=0, device="cpu", cache=False).fit(fs)
    assert est.result_.config["n_train"] == 4 * len(fs)              # trained on the rows and 3 transforms
    margin = lambda x, m: est.model_.decision_function(
        torch.as_tensor(to_network_input(x, m, est.whitener_, est.feature_cfg_))).numpy()
    expect = np.mean([margin(test.x, test.mask)] + [margin(*transform_patch(test.x, test.mask, k))
                                                     for k in PATCH_SYMMETRIES], axis=0)
    d = est.decision_function(test)
    np.testing.assert_allclose(d, expect, rtol=1e-5, atol=1e-6)
    assert not np.allclose(d, margin(test.x, test.mask))             # the mean is not one orientation's
    np.testing.assert_allclose(est.predict_proba(test)[:, 1], 1 / (1 + np.exp(-d)), rtol=1e-6)
    np.testing.assert_array_equal(est.predict(test), (d > 0).astype(int))
    # the whitener is the one of the symmetric copies
    w = FeatureWhitener(mask_threshold=est.feature_cfg_.mask_threshold).fit(*symmetric_copies(fs.x, fs.mask))
    np.testing.assert_allclose(est.whitener_.mean_, w.mean_)


@pytest.mark.usefixtures("one_torch_thread")
def test_estimator_with_the_switch_off_is_the_plain_network():
    fs = _featureset(40)
    test = _featureset(10, seed=5)
    est = NetworkEstimator("sae-reg", _tiny(False, False), seed=0, device="cpu", cache=False).fit(fs)
    assert est.result_.config["n_train"] == len(fs)
    x_tr, m_tr, _, _, w = prepare_inputs(fs, None, est.feature_cfg_)
    np.testing.assert_array_equal(est.whitener_.mean_, w.mean_)
    np.testing.assert_array_equal(est.inputs_["x_train"], x_tr)
    plain = est.model_.decision_function(torch.as_tensor(est.transform(test))).numpy()
    np.testing.assert_array_equal(est.decision_function(test), plain)
    np.testing.assert_allclose(est.predict_proba(test)[:, 1],
                               est.model_.predict_proba(torch.as_tensor(est.transform(test))).numpy())
    # the same training with symmetries=() trains the same network, bit for bit
    none = dataclasses.replace(_tiny(True, True), train=dataclasses.replace(_tiny(True, True).train, symmetries=()))
    other = NetworkEstimator("sae-reg", none, seed=0, device="cpu", cache=False).fit(fs)
    np.testing.assert_array_equal(other.decision_function(test), plain)
