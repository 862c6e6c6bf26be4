"""bnsae.estimators: the networks with the baselines' face (fit / predict_proba / decision_function)."""
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from sklearn.base import clone
from sklearn.exceptions import NotFittedError

from bnsae import config
from bnsae import training as T
from bnsae.baselines import linear_svm
from bnsae.config import BNSAEConfig, PlainSAEConfig, SAEConfig, TrainConfig
from bnsae.detection import Evaluator
from bnsae.estimators import HiddenLayerSVM, NetworkEstimator
from bnsae.experiments import recognition as R
from bnsae.features import FeatureSet, prepare_inputs

pytestmark = pytest.mark.usefixtures("one_torch_thread")   # tiny tensors: see conftest

PROF = T.with_configs(config.profile("ci"), sae=SAEConfig(hidden=8), bnsae=BNSAEConfig(hidden=6),
                      plain_sae=PlainSAEConfig(hidden=6),
                      train=TrainConfig(optimizer="adam", adam_epochs=2, adam_finetune_epochs=1))


def feature_set(n=150, d=4032, seed=0) -> FeatureSet:
    """Rectangle features with a planted label direction; soft masks with holes."""
    g = torch.Generator().manual_seed(seed)
    y = (torch.arange(n) % 2)[torch.randperm(n, generator=g)]
    u = torch.randn(d, generator=g)
    mask = torch.rand(n, d, generator=g).clamp_min(0.1) ** 0.3                  # soft, mostly > 0.75
    x = torch.randn(n, d, generator=g) + 3.0 * (2.0 * y[:, None] - 1) * u / u.norm() * d ** 0.5 / 8
    return FeatureSet(x.numpy().astype(np.float32), mask.numpy().astype(np.float32), y.numpy(),
                      np.arange(n) // 5, np.arange(n) // 10, np.arange(n) % 5, np.zeros((n, 4, 2)))


@pytest.fixture(scope="module")
def split():
    fs = feature_set()
    return fs, np.arange(110), np.arange(110, 150)


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    """The BNSAE_HOME whose model cache holds the fitted network."""
    return tmp_path_factory.mktemp("home")


@pytest.fixture(scope="module")
def fitted(split, home):
    fs, tr, te = split
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("BNSAE_HOME", str(home))
        return NetworkEstimator("sae+bnsae", PROF, seed=0, key={"split": "t"}, test=fs.subset(te)).fit(fs.subset(tr))


def test_transform_gives_prepare_inputs_numbers(split, fitted):
    """The estimator's inputs of new rectangles are exactly those prepare_inputs builds."""
    fs, tr, te = split
    x_tr, m_tr, x_te, m_te, w = prepare_inputs(fs.subset(tr), fs.subset(te), PROF.features)
    assert fitted.transform(fs.subset(te)).dtype == np.float32
    np.testing.assert_array_equal(fitted.transform(fs.subset(te)), x_te)
    np.testing.assert_array_equal(fitted.transform(fs.subset(tr)), x_tr)
    np.testing.assert_array_equal(fitted.whitener_.mean_, w.mean_)
    np.testing.assert_array_equal(fitted.inputs_["x_test"], x_te)
    np.testing.assert_array_equal(fitted.inputs_["mask_train"], m_tr)


def test_fit_is_the_cached_training_of_the_recognition_path(split, fitted, home, monkeypatch):
    """The same cache entry as train_cached on prepare_inputs' arrays: keys did not change."""
    monkeypatch.setenv("BNSAE_HOME", str(home))
    fs, tr, te = split
    x_tr, m_tr, x_te, _, _ = prepare_inputs(fs.subset(tr), fs.subset(te), PROF.features)
    res = T.train_cached("sae+bnsae", x_tr, m_tr, fs.y[tr], x_te, fs.y[te], prof=PROF, seed=0, progress=False,
                         key={"split": "t"})
    assert res.from_cache and not fitted.result_.from_cache
    assert np.array_equal(res.history.loss, fitted.result_.history.loss)
    for k, v in res.model.state_dict().items():
        assert torch.equal(v, fitted.model_.state_dict()[k]), k
    assert fitted.train_seconds_ == fitted.result_.seconds > 0


def test_probabilities_margins_and_labels(split, fitted):
    fs, _, te = split
    X = fs.subset(te)
    p = fitted.predict_proba(X)
    assert p.shape == (len(te), 2) and np.allclose(p.sum(1), 1.0)
    x = torch.as_tensor(fitted.transform(X))
    np.testing.assert_array_equal(p[:, 1], fitted.model_.predict_proba(x).numpy())
    margin = fitted.decision_function(X)
    assert margin.dtype == np.float64
    np.testing.assert_allclose(1 / (1 + np.exp(-margin)), p[:, 1], atol=1e-6)
    np.testing.assert_array_equal(fitted.predict(X), (p[:, 1] > 0.5).astype(int))
    assert fitted.score(X, X.y) > 0.8                              # ClassifierMixin: accuracy
    # the learning curve's last test accuracy is the fitted network's test accuracy
    assert fitted.result_.history.test_acc.iloc[-1] == pytest.approx(fitted.score(X, X.y))


def test_unfitted_and_clone():
    est = NetworkEstimator("sae-reg", PROF, seed=3)
    with pytest.raises(NotFittedError):
        est.predict_proba(feature_set(4))
    c = clone(est)
    assert c.get_params() == est.get_params() and not hasattr(c, "model_")


def test_hidden_layer_svm_is_linear_svm_on_h2(split, fitted):
    fs, tr, te = split
    svm = HiddenLayerSVM(fitted, seed=0, cfg=PROF.baselines).fit(fs.subset(tr), fs.y[tr])
    x_tr, _, x_te, _, _ = prepare_inputs(fs.subset(tr), fs.subset(te), PROF.features)
    with torch.no_grad():
        h_tr = fitted.model_.hidden(torch.as_tensor(x_tr))[-1].numpy()
        h_te = fitted.model_.hidden(torch.as_tensor(x_te))[-1].numpy()
    ref = linear_svm(0, cfg=PROF.baselines).fit(h_tr, fs.y[tr])
    np.testing.assert_array_equal(svm.predict_proba(fs.subset(te)), ref.predict_proba(h_te))
    np.testing.assert_array_equal(svm.decision_function(fs.subset(te)), ref.decision_function(h_te))


def test_score_method_is_one_loop_over_estimators(split, fitted, home, monkeypatch):
    """Table I's scoring of a network: its softmax and SVM scores are those of the estimators."""
    monkeypatch.setenv("BNSAE_HOME", str(home))
    fs, tr, te = split
    study = SimpleNamespace(features=fs, y=np.asarray(fs.y), prof=PROF)
    out = R.score_method(study, "sae+bnsae:literal", tr, te, seed=0, progress=False, split_key={"split": "t"})
    assert list(out["scores"]) == ["sae+bnsae", "sae+bnsae/svm"]
    assert out["estimators"]["sae+bnsae"].result_.from_cache          # the fixture's model, by the same key
    np.testing.assert_array_equal(out["scores"]["sae+bnsae"], fitted.predict_proba(fs.subset(te))[:, 1])
    svm = HiddenLayerSVM(fitted, seed=0, cfg=PROF.baselines).fit(fs.subset(tr), fs.y[tr])
    np.testing.assert_array_equal(out["scores"]["sae+bnsae/svm"], svm.predict_proba(fs.subset(te))[:, 1])
    assert out["train_seconds"] == fitted.train_seconds_
    # train_network (notebooks' recognition.trained) is the same fit
    res, inp = R.train_network(study, "sae+bnsae", tr, te, 0, progress=False, split_key={"split": "t"})
    assert res.from_cache and set(inp) == {"x_train", "mask_train", "x_test", "mask_test", "y_train", "y_test",
                                           "whitener"}
    with pytest.raises(ValueError, match="unknown method"):
        R.method_estimators(study, "no-such-method", 0)


def test_evaluator_from_a_fitted_estimator(fitted):
    ev = Evaluator.from_estimator(fitted, batch=64)
    assert ev.whitener is fitted.whitener_ and ev.model is fitted.model_
    assert ev.feature_cfg == PROF.features and ev.batch == 64 and ev.device is None
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    depth = np.full((120, 160), 1.0, np.float32)
    rects = np.array([[[60, 40], [100, 40], [100, 70], [60, 70]], [[50, 50], [90, 60], [85, 80], [45, 70]]], float)
    ref = Evaluator(fitted.whitener_, fitted.model_, PROF.features, device="cpu").margin(rgb, depth, rects)
    np.testing.assert_array_equal(Evaluator.from_estimator(fitted, device="cpu").margin(rgb, depth, rects), ref)


def test_validation_set_and_no_cache(split, tmp_path, monkeypatch):
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))
    fs, tr, te = split
    est = NetworkEstimator("sae-l1", PROF, seed=1, cache=False, validation=fs.subset(te)).fit(fs.subset(tr))
    h = est.result_.history
    sup = h[h.stage.isin(["softmax", "finetune"])]
    assert sup.val_acc.notna().all() and h.test_acc.isna().all()
    assert sup.val_acc.iloc[-1] == pytest.approx(est.score(fs.subset(te), fs.y[te]))
    assert not (tmp_path / "data" / "cache" / "models").exists()
