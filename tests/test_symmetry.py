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
    assert not tc.symmetry_train and not tc.symmetry_test     # off until the repeated folds decide (decisions.md)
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
    tc = config.TrainConfig(symmetry_train=True, symmetry_test=True)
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
    tc = config.TrainConfig(symmetry_train=True, symmetry_test=True)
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


def _ramp(n=2):
    """Features whose every block is ``col + 10 row`` (+ 100 per rectangle), mask all ones."""
    r, c = np.meshgrid(np.arange(S), np.arange(S), indexing="ij")
    block = (c + 10 * r).astype(np.float32)
    x = np.stack([np.tile(block, (len(CHANNELS), 1, 1)) + 100 * i for i in range(n)]).reshape(n, D)
    return x, np.ones_like(x)


def test_shift_moves_columns_along_the_closing_axis_and_masks_what_enters():
    x, m = _ramp()
    for kind, px in (("shift+", 1), ("shift-", -1)):
        fx, fm = transform_patch(x, m, kind)
        xb, mb = fx.reshape(2, len(CHANNELS), S, S), fm.reshape(2, len(CHANNELS), S, S)
        if px > 0:
            np.testing.assert_array_equal(xb[1, 3, 5, 1:], 100 + 50 + np.arange(S - 1))    # column j holds j - 1
            assert (mb[..., 0] == 0).all() and (xb[..., 0] == 0).all() and (mb[..., 1:] == 1).all()
        else:
            np.testing.assert_array_equal(xb[0, 0, 2, :-1], 20 + np.arange(1, S))          # column j holds j + 1
            assert (mb[..., -1] == 0).all() and (mb[..., :-1] == 1).all()
    back, bm = transform_patch(*transform_patch(x, m, "shift+"), "shift-")
    keep = np.zeros((len(CHANNELS), S, S), bool)
    keep[..., :-1] = True                                  # the last column is lost, the rest is back
    np.testing.assert_array_equal(back.reshape(2, -1)[:, keep.ravel()], x[:, keep.ravel()])
    assert (bm.reshape(2, -1)[:, ~keep.ravel()] == 0).all()
    xt, mt = transform_patch(torch.as_tensor(x), torch.as_tensor(m), "shift+")
    assert torch.is_tensor(xt)
    np.testing.assert_array_equal(xt.numpy(), transform_patch(x, m, "shift+")[0])
    from bnsae.features.symmetries import shift_patch
    np.testing.assert_array_equal(shift_patch(x, m, 0)[0], x)
    with pytest.raises(ValueError, match="leaves nothing"):
        shift_patch(x, m, S)


def test_zoom_magnifies_about_the_centre_and_masks_the_border_it_lacks():
    from bnsae.features.symmetries import ZOOM, zoom_patch
    x, m = _ramp(1)
    same, sm = zoom_patch(x, m, 1.0)
    np.testing.assert_allclose(same, x, atol=1e-4)
    np.testing.assert_allclose(sm, m, atol=1e-6)
    zin, min_ = transform_patch(x, m, "zoom-in")
    zout, mout = transform_patch(x, m, "zoom-out")
    zi, zo = zin.reshape(len(CHANNELS), S, S)[0], zout.reshape(len(CHANNELS), S, S)[0]
    # a linear ramp stays linear: its slope along the columns is multiplied by the factor
    np.testing.assert_allclose(zi[12, 8:16] - zi[12, 7:15], 1 / ZOOM, rtol=1e-4)
    np.testing.assert_allclose(zo[12, 8:16] - zo[12, 7:15], ZOOM, rtol=1e-4)
    # the centre (between pixels 11 and 12) is fixed
    np.testing.assert_allclose((zi[11, 11] + zi[12, 12]) / 2, (x[0, 11 * S + 11] + x[0, 12 * S + 12]) / 2, atol=1e-3)
    # zooming in keeps the mask whole; zooming out samples outside the patch at the border: masked
    assert (min_ > 0.999).all()
    mo = mout.reshape(len(CHANNELS), S, S)[0]
    assert mo[0, 0] < 0.75 and mo[12, 0] < 0.75 and (mo[2:-2, 2:-2] > 0.999).all()
    with pytest.raises(ValueError, match="positive"):
        zoom_patch(x, m, 0.0)


def test_invariances_go_through_the_one_mechanism():
    assert check_symmetries(("mirror-cols", "shift+", "shift-", "zoom-in")) == ("mirror-cols", "shift+", "shift-",
                                                                                "zoom-in")
    x, m = _features(3)
    xs, ms = symmetric_copies(x, m, ("shift+", "zoom-out"))
    assert xs.shape == (9, D)
    np.testing.assert_array_equal(xs[3:6], transform_patch(x, m, "shift+")[0])
    np.testing.assert_array_equal(ms[6:], transform_patch(x, m, "zoom-out")[1])


def test_a_non_patch_input_gets_an_error_naming_the_shapes():
    from bnsae.features.symmetries import symmetric_copies
    with pytest.raises(ValueError, match=r"shape \(N, 4032\).*\(3, 10\)"):
        symmetric_copies(np.zeros((3, 10)), np.zeros((3, 10)))
    with pytest.raises(ValueError, match="mask's shape"):
        symmetric_copies(np.zeros((2, 4032)), np.zeros((2, 576)))
