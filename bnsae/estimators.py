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
  ``key``; docs/method.md s.4-s.6);
* ``transform(X)`` gives the network inputs of new rectangles with the fitted
  whitener, ``decision_function(X)`` the logit margin ``z1 - z0`` (the log-odds
  the search ranks on), ``predict_proba(X)`` ``[1 - P, P]`` with
  ``P = P(y = 1 | X)`` (eq. 3), ``predict(X)``, and ``hidden(X)`` the top hidden
  layer ``h2``.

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
from .features import prepare_inputs, to_network_input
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
                 progress: bool = False, key=None, cache: bool = True, test=None, validation=None):
        self.method = method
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
        x_tr, m_tr, x_te, m_te, whitener = prepare_inputs(X, self.test, prof.features)
        self.whitener_, self.feature_cfg_ = whitener, prof.features
        y_te = None if self.test is None else self.test.y
        x_va = None if self.validation is None else self.transform(self.validation)
        y_va = None if self.validation is None else self.validation.y
        data = TrainData(x_tr, m_tr, y, x_te, y_te, x_va, y_va)
        if self.cache:
            res = algorithm1_cached(self.method, data, prof, self.seed, self.device, self.progress, self.key)
        else:
            res = algorithm1(self.method, data, prof, self.seed, self.device, self.progress)
        self.result_, self.model_, self.train_seconds_ = res, res.model, res.seconds
        self.inputs_ = dict(x_train=x_tr, mask_train=m_tr, x_test=x_te, mask_test=m_te, y_train=y, y_test=y_te)
        self.classes_ = np.array([0, 1])
        return self

    def transform(self, X) -> np.ndarray:
        """Network inputs ``(N, 4032)`` float32 of the rectangles ``X`` (``.x``, ``.mask``):
        training-set whitening with the fitted whitener (Lenz step 7) times the scaled mask
        (step 9): :func:`bnsae.features.to_network_input`, the path training and detection run."""
        check_is_fitted(self, "whitener_")
        return to_network_input(X.x, X.mask, self.whitener_, self.feature_cfg_)

    def _inputs(self, X) -> torch.Tensor:
        check_is_fitted(self, "model_")
        return torch.as_tensor(self.transform(X), dtype=torch.float32)

    def decision_function(self, X) -> np.ndarray:
        """Logit margin ``z1 - z0`` ``(N,)`` float64: the log-odds of graspable (no saturation)."""
        x = self._inputs(X)
        return self.model_.decision_function(x).cpu().numpy()

    def predict_proba(self, X) -> np.ndarray:
        """``(N, 2)``: ``[1 - P, P]`` with ``P = P(y = 1 | X(G))`` (eq. 3) from the softmax."""
        x = self._inputs(X)
        p = self.model_.predict_proba(x).cpu().numpy()
        return np.stack([1 - p, p], axis=1)

    def predict(self, X) -> np.ndarray:
        """Labels ``(N,)``: 1 = graspable."""
        x = self._inputs(X)
        return self.model_.predict(x).cpu().numpy()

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
