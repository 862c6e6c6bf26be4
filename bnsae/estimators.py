"""The networks with the baselines' face: scikit-learn estimators fitted on rectangle features.

:class:`NetworkEstimator` is one network variant (``sae-reg``, ``sae+bnsae``,
``sae+bnsae:gate``, ...; :data:`bnsae.models.VARIANTS`) as an estimator of the
kind :mod:`bnsae.baselines` builds. Its ``X`` is a
:class:`bnsae.features.FeatureSet` (Lenz steps 1-7: the case-wise whitened
patches and their masks, before training-set whitening):

* ``fit(X, y)`` fits the training-set whitener on ``X`` only (Lenz step 7) and
  builds the network inputs (step 9), both by
  :func:`bnsae.features.prepare_inputs`, then trains the network by Algorithm 1
  (:func:`bnsae.training.algorithm1_cached`, cached per data, configs, seed and
  ``key``; docs/method.md s.4-s.6). With ``TrainConfig.symmetry_train`` the
  whitener is fitted on ``X`` and its mirrors and half turn
  (:func:`bnsae.features.symmetries.symmetric_copies`), so that it is invariant
  under them and the copies Algorithm 1 adds (:func:`bnsae.training.with_symmetries`)
  are exactly the network inputs of the transformed patches. ``unlabelled`` (a
  FeatureSet of windows without labels, :mod:`bnsae.unlabelled`) joins the two
  autoencoders' pretraining only, as network inputs under the whitener fitted on
  ``X``;
* ``transform(X)`` gives the network inputs of new rectangles with the fitted
  whitener, ``decision_function(X)`` the logit margin ``z1 - z0`` (the log-odds
  the search ranks on), ``predict_proba(X)`` ``[1 - P, P]`` with
  ``P = P(y = 1 | X)`` (eq. 3), ``predict(X)``, and ``hidden(X)`` the top hidden
  layer ``h2``. With ``TrainConfig.symmetry_test`` the margin is the mean over
  the patch and its transforms ``TrainConfig.symmetries``
  (:func:`bnsae.features.symmetries.symmetric_mean`), ``P`` its logistic and the
  label its sign, as the search's rerank scores windows.

:class:`HiddenLayerSVM` is Table I's second scorer of each network: a linear
SVM (:func:`bnsae.baselines.linear_svm`) on the top hidden layer of an already
fitted :class:`NetworkEstimator` (which it never refits).

Table I scores every method by one loop over such estimators
(:func:`bnsae.experiments.recognition.score_method`), and the detection
:class:`bnsae.detection.Evaluator` is built from a fitted network by
:meth:`~bnsae.detection.Evaluator.from_estimator`.
"""
from __future__ import annotations

import numpy as np
import torch
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.utils.validation import check_is_fitted

from . import config
from .baselines import linear_svm
from .features import FeatureWhitener, prepare_inputs, scaled_mask, to_network_input
from .features.symmetries import check_symmetries, symmetric_copies, symmetric_mean
from .training import TrainData, algorithm1, algorithm1_cached


class NetworkEstimator(ClassifierMixin, BaseEstimator):
    """A network variant trained by Algorithm 1, whitener inside (module doc).

    ``prof``: the profile whose feature and network configs are used (default:
    the active one at ``fit``); ``seed``: initialisation and mini-batch order
    (default ``prof.train.seed``); ``key``: any JSON-able extra for the model
    cache key (e.g. the split); ``cache=False`` trains without the caches.
    ``test``/``validation``: held-out :class:`~bnsae.features.FeatureSet` s whose
    accuracy the learning curve (``result_.history``, the paper's Fig. 8) records
    at every supervised iteration; they never influence the fit.

    Fitted attributes: ``whitener_`` (:class:`~bnsae.features.FeatureWhitener`),
    ``model_`` (:class:`~bnsae.models.EvaluationModel`, eval mode, CPU),
    ``result_`` (:class:`~bnsae.training.TrainResult`), ``train_seconds_``,
    ``feature_cfg_``, ``inputs_`` (the network inputs it trained and was
    monitored on, keys ``x_train, mask_train, x_test, mask_test, y_train,
    y_test``), ``classes_``.
    """

    def __init__(self, method: str = "sae+bnsae", prof=None, seed: int | None = None, device=None,
                 progress: bool = False, key=None, cache: bool = True, test=None, validation=None,
                 unlabelled=None):
        self.method = method
        self.unlabelled = unlabelled
        self.prof = prof
        self.seed = seed
        self.device = device
        self.progress = progress
        self.key = key
        self.cache = cache
        self.test = test
        self.validation = validation

    def fit(self, X, y=None) -> "NetworkEstimator":
        """Whitener and network inputs from ``X`` (a FeatureSet; ``y`` default ``X.y``), then Algorithm 1."""
        prof = self.prof or config.profile()
        y = X.y if y is None else y
        x_tr, m_tr, x_te, m_te, whitener = self._prepare(X, prof)
        self.whitener_, self.feature_cfg_ = whitener, prof.features
        tc = prof.train
        self.test_symmetries_ = check_symmetries(tc.symmetries) if tc.symmetry_test else ()
        y_te = None if self.test is None else self.test.y
        x_va = None if self.validation is None else self.transform(self.validation)
        y_va = None if self.validation is None else self.validation.y
        x_u = m_u = None
        if self.unlabelled is not None and len(self.unlabelled):
            x_u, m_u = self.transform(self.unlabelled), scaled_mask(self.unlabelled.mask, prof.features)
        data = TrainData(x_tr, m_tr, y, x_te, y_te, x_va, y_va, x_u, m_u)
        if self.cache:
            res = algorithm1_cached(self.method, data, prof, self.seed, self.device, self.progress, self.key)
        else:
            res = algorithm1(self.method, data, prof, self.seed, self.device, self.progress)
        self.result_, self.model_, self.train_seconds_ = res, res.model, res.seconds
        self.inputs_ = dict(x_train=x_tr, mask_train=m_tr, x_test=x_te, mask_test=m_te, y_train=y, y_test=y_te)
        self.classes_ = np.array([0, 1])
        return self

    def _prepare(self, X, prof):
        """:func:`bnsae.features.prepare_inputs`, the whitener fitted on ``X``'s symmetric copies
        where ``prof.train.symmetry_train`` (module doc)."""
        tc, cfg = prof.train, prof.features
        kinds = check_symmetries(tc.symmetries)
        if not tc.symmetry_train or not kinds:
            return prepare_inputs(X, self.test, cfg)
        w = FeatureWhitener(mask_threshold=cfg.mask_threshold).fit(*symmetric_copies(X.x, X.mask, kinds, cfg))
        build = lambda fs: (to_network_input(fs.x, fs.mask, w, cfg), scaled_mask(fs.mask, cfg))
        (x_tr, m_tr), (x_te, m_te) = build(X), (build(self.test) if self.test is not None else (None, None))
        return x_tr, m_tr, x_te, m_te, w

    def transform(self, X) -> np.ndarray:
        """Network inputs ``(N, 4032)`` float32 of the rectangles ``X`` (``.x``, ``.mask``):
        training-set whitening with the fitted whitener (Lenz step 7) times the scaled mask
        (step 9): :func:`bnsae.features.to_network_input`, the path training and detection run."""
        check_is_fitted(self, "whitener_")
        return to_network_input(X.x, X.mask, self.whitener_, self.feature_cfg_)

    def _inputs(self, X) -> torch.Tensor:
        check_is_fitted(self, "model_")
        return torch.as_tensor(self.transform(X), dtype=torch.float32)

    def _margin_of(self, x, mask) -> np.ndarray:
        """The network's logit margin on features ``x`` with masks ``mask`` (one orientation)."""
        xi = torch.as_tensor(to_network_input(x, mask, self.whitener_, self.feature_cfg_), dtype=torch.float32)
        return self.model_.decision_function(xi).cpu().numpy()

    def _symmetric(self) -> tuple:
        return getattr(self, "test_symmetries_", ())

    def decision_function(self, X) -> np.ndarray:
        """Logit margin ``z1 - z0`` ``(N,)`` float64: the log-odds of graspable (no saturation);
        the mean over the patch and its transforms with ``symmetry_test`` (module doc)."""
        check_is_fitted(self, "model_")
        if self._symmetric():
            return symmetric_mean(self._margin_of, X.x, X.mask, self._symmetric(), self.feature_cfg_)
        return self.model_.decision_function(self._inputs(X)).cpu().numpy()

    def predict_proba(self, X) -> np.ndarray:
        """``(N, 2)``: ``[1 - P, P]`` with ``P = P(y = 1 | X(G))`` (eq. 3) from the softmax
        (with ``symmetry_test``: the logistic of the mean margin)."""
        check_is_fitted(self, "model_")
        if self._symmetric():
            p = 1.0 / (1.0 + np.exp(-self.decision_function(X)))
        else:
            p = self.model_.predict_proba(self._inputs(X)).cpu().numpy()
        return np.stack([1 - p, p], axis=1)

    def predict(self, X) -> np.ndarray:
        """Labels ``(N,)``: 1 = graspable (with ``symmetry_test``: the mean margin is positive)."""
        if self._symmetric():
            return (self.decision_function(X) > 0).astype(np.int64)
        return self.model_.predict(self._inputs(X)).cpu().numpy()

    def hidden(self, X) -> np.ndarray:
        """The top hidden layer ``h2 (N, H2)`` of the rectangles ``X``."""
        x = self._inputs(X)
        with torch.no_grad():
            return self.model_.hidden(x)[-1].cpu().numpy()


class HiddenLayerSVM(ClassifierMixin, BaseEstimator):
    """Table I's SVM scorer: :func:`bnsae.baselines.linear_svm` on the top hidden layer of
    ``network``, a :class:`NetworkEstimator` fitted beforehand (``fit`` fits the SVM only)."""

    def __init__(self, network: NetworkEstimator, seed: int = 0, cfg: config.BaselineConfig | None = None):
        self.network = network
        self.seed = seed
        self.cfg = cfg

    def fit(self, X, y) -> "HiddenLayerSVM":
        self.svm_ = linear_svm(self.seed, cfg=self.cfg).fit(self.network.hidden(X), y)
        self.classes_ = self.svm_.classes_
        return self

    def decision_function(self, X) -> np.ndarray:
        check_is_fitted(self, "svm_")
        return self.svm_.decision_function(self.network.hidden(X))

    def predict_proba(self, X) -> np.ndarray:
        """Logistic of the SVM's decision value (a monotone score, uncalibrated), as ``(N, 2)``."""
        check_is_fitted(self, "svm_")
        return self.svm_.predict_proba(self.network.hidden(X))

    def predict(self, X) -> np.ndarray:
        check_is_fitted(self, "svm_")
        return self.svm_.predict(self.network.hidden(X))
