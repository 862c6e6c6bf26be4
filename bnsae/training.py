"""Algorithm 1 of Shao et al. (with Lenz's schedule): greedy layer-wise training.

:func:`algorithm1` runs the four stages in order on a :class:`TrainData`, each
stage one function that returns its history rows (:class:`StageLog`):

1. :func:`pretrain_layer1` (``pretrain1``): layer 1 as an autoencoder of the
   masked input (Algorithm 1 step 1; SAE: Lenz's cost with L_W, then
   :meth:`SAELayer.rescale_`; docs/method.md s.4).
2. :func:`pretrain_layer2` (``pretrain2``): layer 2 as an autoencoder of ``h1``
   (steps 2-5; BN-SAE with gamma, beta, eqs. (5)-(10), or the plain SAE of the
   baselines; docs/method.md s.5). A plain layer 2 (baselines) is then
   rescaled like layer 1 (:meth:`PlainSAELayer.rescale_`, Lenz's
   ``scaleAndBiasWeights`` on both layers).
3. :func:`fit_softmax` (``softmax``): the classifier on the fixed ``h2`` (step
   6, eq. (12)), cross-entropy + L2 1e-6 N: a strictly convex problem, solved
   to convergence by full-batch L-BFGS whatever ``TrainConfig.optimizer`` is
   (Lenz uses L-BFGS here), in float64 on column-standardised ``h2`` (a change
   of variables, not of the problem: the penalty is on the original weights),
   until the largest gradient entry per sample is below ``softmax_tol`` or
   ``softmax_max_iters``.
4. :func:`finetune` (``finetune``, optional): all layers jointly,
   cross-entropy + small L2/L1 and L_W (s = 300, beta = 5e4),
   ``finetune_epochs x iters_per_epoch`` iterations (L-BFGS) or
   ``adam_finetune_epochs`` at ``adam_finetune_lr`` (docs/method.md s.6).

Stages 1 and 2 are unsupervised: given unlabelled rows (``TrainData.x_unlabelled``,
:mod:`bnsae.unlabelled`) they train on the labelled rows followed by those; stages 3 and 4
on the labelled rows only.

Layer 1 is the same for every variant sharing its kind (e.g. ``sae-reg``,
``sae+bnsae`` and each ``sae+bnsae:<reading>``: the initialisation of
layer 1 is drawn first from the seeded generator, and its stage sees only
``x`` and ``mask``), so :func:`algorithm1_cached` trains it once and caches it
(``kind="layer1"``, keyed on the layer-1 kind, L_W, seed, configs, sizes and
a sha256 of ``x`` and ``mask``) with the generator state after the stage and
the stage's history and seconds: a later variant resumes from there as if
it had trained layer 1 itself, and its ``seconds`` include layer 1's.

The autoencoder and fine-tuning stages run either full-batch L-BFGS
(``torch.optim.LBFGS``, strong Wolfe line search, one ``step`` per iteration
with an evaluation cache so the restart of each ``step`` costs nothing) or
mini-batch Adam (one history row per epoch), per ``TrainConfig.optimizer``.
Adam's mini-batch is ``adam_batch``, shrunk where the training set would give
fewer than ``adam_min_batches`` batches per epoch, so that a small training
set (the CI profile, the 61-image real sample) still gets as many parameter
updates per epoch as Cornell does. Losses are sums over the batch with
weight penalties scaled by the batch size (Lenz's ``N`` factors).

Every stage trains on the rows of :func:`with_symmetries`: with
``TrainConfig.symmetry_train`` each training row followed by its mirrors and half turn
(``TrainConfig.symmetries``, :func:`bnsae.features.symmetries.symmetric_copies`) with the
same label, so the patch's symmetries reach the autoencoders' pretraining, the softmax and
fine-tuning alike, whoever calls Algorithm 1 (the recognition networks, the search-trained
evaluator of :mod:`bnsae.mining`). Held-out sets are not augmented.

The history has one row per iteration (L-BFGS) or epoch (Adam): ``stage``,
``iteration`` (global), ``loss``, ``train_acc``, ``test_acc``, ``val_acc``
(accuracies NaN during pretraining, or where the set is absent) - the data of
the paper's Fig. 8. Batch-norm running statistics are set to the full
training set's statistics at the end of each stage, so the model in eval mode
reproduces the training-mode output on the training set.

:func:`train_model` and :func:`train_cached` are the keyword forms (arrays and
configs as separate arguments) of :func:`algorithm1` and
:func:`algorithm1_cached`.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from typing import Any, Callable, NamedTuple

import numpy as np
import pandas as pd
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm.auto import tqdm

from . import cache as _cache
from . import config as _config
from .config import BNSAEConfig, FeatureConfig, PlainSAEConfig, Profile, SAEConfig, TrainConfig
from .features.symmetries import check_symmetries, symmetric_copies
from .models import (VARIANT_SPEC, EvaluationModel, PlainSAELayer, SAELayer, build_model, canonical_method,
                     layer_readings, model_from_payload, model_payload, parse_method)
from .penalties import weight_l1, weight_penalty

HISTORY_COLUMNS = ["stage", "iteration", "loss", "train_acc", "test_acc", "val_acc"]
NAN = float("nan")


# --------------------------------------------------------------------------- data and results
@dataclass(frozen=True)
class TrainData:
    """What Algorithm 1 trains on: network inputs ``x (N, D)`` (Lenz step 9 output),
    their scaled masks ``mask (N, D)`` and labels ``y (N,)`` (1 = graspable); optional
    held-out sets whose accuracy the history records at every supervised iteration
    (``x_test``/``y_test``, ``x_val``/``y_val``; never used to fit); optional unlabelled
    inputs ``x_unlabelled``/``mask_unlabelled`` that only the two autoencoders' pretraining
    takes (``TrainConfig.unlabelled_per_image``, :mod:`bnsae.unlabelled`). numpy or torch."""
    x: Any
    mask: Any
    y: Any
    x_test: Any = None
    y_test: Any = None
    x_val: Any = None
    y_val: Any = None
    x_unlabelled: Any = None
    mask_unlabelled: Any = None

    def fingerprint(self) -> str:
        """sha256 over every array (the model cache key's ``data``; the unlabelled arrays only
        where given, so that a set without them keeps its key)."""
        extra = () if self.x_unlabelled is None else (self.x_unlabelled, self.mask_unlabelled)
        return data_fingerprint(self.x, self.mask, self.y, self.x_test, self.y_test, self.x_val, self.y_val, *extra)

    def pretraining_rows(self) -> tuple:
        """``(x, mask)`` the autoencoders pretrain on: the labelled rows, then the unlabelled ones."""
        if self.x_unlabelled is None:
            return self.x, self.mask
        cat = torch.cat if torch.is_tensor(self.x) else np.concatenate
        return cat([self.x, self.x_unlabelled]), cat([self.mask, self.mask_unlabelled])

    def to(self, device) -> "TrainData":
        """Inputs and masks as float32, labels as int64 tensors on ``device``."""
        f32, i64 = torch.float32, torch.long
        return TrainData(*(_as_tensor(getattr(self, f.name), i64 if f.name.startswith("y") else f32, device)
                           for f in dataclasses.fields(self)))


@dataclass
class TrainResult:
    model: EvaluationModel                      # eval mode, on CPU
    history: pd.DataFrame                       # one row per iteration (see module doc)
    seconds: float                              # wall time of training
    config: dict                                # variant, seed and every config used
    stats: dict = field(default_factory=dict)   # function evaluations / FLOP counts per stage
    from_cache: bool = False


@dataclass
class StageLog:
    """One stage's history rows ``(stage, iteration within the stage, loss, train_acc,
    test_acc, val_acc)`` and statistics (``evals``, ``seconds``, ``iters``; empty when
    the stage ran no iteration)."""
    rows: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- optimiser drivers
def _bn_modules(model: nn.Module) -> list[nn.BatchNorm1d]:
    return [m for m in model.modules() if isinstance(m, nn.BatchNorm1d)]


class _Point(NamedTuple):
    """One evaluation of the full-batch objective."""
    flat: torch.Tensor                 # the parameters, flattened
    loss: float
    grads: list                        # gradient of each parameter
    buffers: list                      # BN buffers after the evaluation
    correct: int | None                # correct training predictions (None: unsupervised)


class _FullBatchLBFGS:
    """``torch.optim.LBFGS`` driven one iteration per ``step`` with an evaluation cache.

    ``step`` re-evaluates the closure at its start; that point (the previous
    iteration's accepted line-search point) was already evaluated, so the
    cache hands back its loss and gradient, and the BN buffers of that
    evaluation (BN momentum is 1 during full-batch training, so its running
    statistics are the full-batch statistics at the accepted parameters).
    """

    def __init__(self, params, loss_fn, model, history_size: int, cache_size: int = 8):
        self.params = [p for p in params]
        self.loss_fn = loss_fn
        self.buffers = [b for b in model.buffers() if b.dtype.is_floating_point]
        self.opt = torch.optim.LBFGS(self.params, lr=1.0, max_iter=1, max_eval=26,
                                     history_size=history_size, line_search_fn="strong_wolfe",
                                     tolerance_grad=1e-9, tolerance_change=1e-12)
        self.cache: list[_Point] = []
        self.cache_size = cache_size
        self.evals = 0

    def _flat(self):
        return torch.cat([p.detach().reshape(-1) for p in self.params])

    def _lookup(self, flat):
        for point in reversed(self.cache):
            if torch.equal(point.flat, flat):
                return point
        return None

    def _restore(self, point: _Point):
        for p, g in zip(self.params, point.grads):
            if p.grad is None:
                p.grad = g.clone()
            else:
                p.grad.copy_(g)
        for b, v in zip(self.buffers, point.buffers):
            b.copy_(v)

    def evaluate(self) -> _Point:
        """The objective at the current parameters (from the cache where already evaluated,
        restoring that evaluation's gradients and BN buffers)."""
        flat = self._flat()
        point = self._lookup(flat)
        if point is not None:
            self._restore(point)
            return point
        for p in self.params:
            p.grad = None
        loss, correct = self.loss_fn(None)
        loss.backward()
        self.evals += 1
        point = _Point(flat, float(loss.detach()),
                       [p.grad.detach().clone() if p.grad is not None else torch.zeros_like(p) for p in self.params],
                       [b.detach().clone() for b in self.buffers],
                       int(correct) if correct is not None else None)
        self.cache.append(point)
        del self.cache[:-self.cache_size]
        return point

    def max_abs_gradient(self) -> float:
        """Largest gradient entry at the current (accepted) point: a cache hit."""
        return max(float(g.abs().max()) for g in self.evaluate().grads)

    def iteration(self) -> tuple[float, int | None]:
        """One L-BFGS iteration; returns (loss, correct training predictions) at the new point."""
        self.opt.step(lambda: self.evaluate().loss)
        point = self.evaluate()           # the accepted point: a cache hit, restores its BN buffers
        return point.loss, point.correct


class _MiniBatchAdam:
    """Adam over shuffled mini-batches of near-equal size (at most ``batch``); one ``iteration`` = one epoch."""

    def __init__(self, params, loss_fn, n: int, batch: int, lr: float, generator, device):
        self.params = [p for p in params]
        self.loss_fn, self.n, self.batch = loss_fn, n, batch
        try:          # fused: one kernel per step (2.5 -> 0.35 ms per step for 200 x 4032 on this CPU)
            self.opt = torch.optim.Adam(self.params, lr=lr, fused=True)
        except (RuntimeError, TypeError, ValueError):
            self.opt = torch.optim.Adam(self.params, lr=lr)
        self.generator, self.device = generator, device
        self.evals = 0.0              # in full-data passes

    def iteration(self) -> tuple[float, int | None]:
        perm = torch.randperm(self.n, generator=self.generator).to(self.device)
        total, correct = 0.0, 0
        # ceil(n / batch) near-equal batches (no 1-row remainder batch, which BN cannot normalise);
        # at most n // 2 of them, so that a tiny training set still gives batches of 2 rows or more
        for idx in torch.tensor_split(perm, max(1, min(math.ceil(self.n / self.batch), self.n // 2))):
            self.opt.zero_grad(set_to_none=True)
            loss, c = self.loss_fn(idx)
            (loss / idx.numel()).backward()
            self.opt.step()
            total += float(loss.detach())
            if c is not None:
                correct += int(c)
        self.evals += 1.0
        return total, (correct if c is not None else None)


def adam_batch_size(tc: TrainConfig, n: int) -> int:
    """``adam_batch``, or smaller so that an epoch of ``n`` vectors has ``adam_min_batches`` batches."""
    if math.ceil(n / tc.adam_batch) >= tc.adam_min_batches:
        return tc.adam_batch
    return max(1, math.ceil(n / max(1, tc.adam_min_batches)))


def _make_driver(tc: TrainConfig, params, loss_fn, module, n, generator, device, lr=None):
    """The stage's optimiser per ``tc.optimizer``: full-batch L-BFGS or mini-batch Adam."""
    if tc.optimizer == "lbfgs":
        return _FullBatchLBFGS(params, loss_fn, module, tc.lbfgs_history)
    if tc.optimizer == "adam":
        return _MiniBatchAdam(params, loss_fn, n, adam_batch_size(tc, n), tc.adam_lr if lr is None else lr,
                              generator, device)
    raise ValueError(f"unknown optimizer {tc.optimizer!r} (use 'lbfgs' or 'adam')")


def _run_stage(stage: str, driver, module: nn.Module, n_iter: int, n_train: int, evaluate=None,
               converged=None, bar=None) -> StageLog:
    """Up to ``n_iter`` iterations of ``driver`` -> the stage's :class:`StageLog`.

    Full-batch drivers train with BN momentum 1 on ``module`` (running statistics =
    the full batch's). Where the loss counts correct predictions, a row carries the
    training accuracy and ``evaluate() -> (test_acc, val_acc)``;
    ``converged(driver, loss, previous_loss)`` may end the stage early.
    """
    log = StageLog()
    if n_iter <= 0:
        return log
    old = _set_bn_momentum(module, 1.0 if isinstance(driver, _FullBatchLBFGS) else None)
    ts = time.perf_counter()
    previous = math.inf
    for i in range(1, n_iter + 1):
        loss, correct = driver.iteration()
        tr = te = va = NAN
        if correct is not None:
            tr = correct / n_train
            te, va = evaluate() if evaluate is not None else (NAN, NAN)
        log.rows.append((stage, i, loss, tr, te, va))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(stage=stage, loss=f"{loss:.4g}")
        if converged is not None and converged(driver, loss, previous):
            break
        previous = loss
    for bn, m in zip(_bn_modules(module), old):
        bn.momentum = m
    log.stats = {"evals": driver.evals, "seconds": time.perf_counter() - ts, "iters": len(log.rows)}
    return log


class _SoftmaxProblem(nn.Module):
    """The softmax stage's convex problem in standardised coordinates (float64).

    ``z = (h2 - mu) / sd``; logits ``z V^T + c`` equal ``h2 W^T + b`` with
    ``W = V / sd``, ``b = c - W mu``; the penalty ``N l2 |W|^2`` is on ``W``,
    so the minimiser is that of the original problem. Constant columns
    (``sd`` ~ 0) keep ``sd = 1``.
    """

    def __init__(self, clf, h2: torch.Tensor, y: torch.Tensor, l2: float):
        super().__init__()
        dt = torch.float64
        h = h2.detach().to(dt)
        self.mu = h.mean(0)                                                    # (H,)
        sd = h.std(0) if h.shape[0] > 1 else torch.ones_like(self.mu)
        self.sd = torch.where(sd > 1e-6, sd, torch.ones_like(sd))              # (H,)
        self.z = (h - self.mu) / self.sd                                       # (N, H)
        self.y, self.clf = y, clf
        self.lam = y.shape[0] * l2
        W0, b0 = clf.weight.detach().to(dt), clf.bias.detach().to(dt)
        self.V = nn.Parameter(W0 * self.sd)                                    # (2, H)
        self.c = nn.Parameter(b0 + W0 @ self.mu)                               # (2,)

    def loss(self, idx=None):
        logits = self.z @ self.V.t() + self.c                                  # (N, 2)
        loss = F.cross_entropy(logits, self.y, reduction="sum") + self.lam * (self.V / self.sd).square().sum()
        return loss, _accuracy(logits.detach(), self.y)

    @torch.no_grad()
    def write_back(self):
        W = self.V / self.sd
        self.clf.weight.copy_(W.to(self.clf.weight.dtype))
        self.clf.bias.copy_((self.c - W @ self.mu).to(self.clf.bias.dtype))


# --------------------------------------------------------------------------- helpers
def _take(t, idx):
    return t if idx is None else t.index_select(0, idx)


@torch.no_grad()
def _calibrate_bn(layer: nn.Module, inp: torch.Tensor) -> None:
    """Running statistics of each BN of ``layer`` := statistics over all of ``inp`` (full-batch)."""
    bns = _bn_modules(layer)
    if not bns:
        return
    old = [(bn.momentum, bn.training) for bn in bns]
    for bn in bns:
        bn.momentum = 1.0
        bn.train()
    layer(inp)
    for bn, (mom, tr) in zip(bns, old):
        bn.momentum = mom
        bn.train(tr)


def _set_bn_momentum(model: nn.Module, momentum: float | None) -> list:
    bns = _bn_modules(model)
    old = [bn.momentum for bn in bns]
    if momentum is not None:
        for bn in bns:
            bn.momentum = momentum
    return old


def _accuracy(logits: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return ((logits[:, 1] > logits[:, 0]).long() == y).sum()


@torch.no_grad()
def _held_out_accuracies(logits_of: Callable, held_out) -> tuple[float, float]:
    """``(test_acc, val_acc)`` of ``logits_of`` on ``held_out = [(x_test, y_test), (x_val, y_val)]`` (NaN where absent)."""
    return tuple(float(_accuracy(logits_of(x), y)) / len(y) if x is not None else NAN for x, y in held_out)


def _weights(model: EvaluationModel) -> list[torch.Tensor]:
    return [model.layer1.weight, model.layer2.weight, model.classifier.weight]


def data_fingerprint(*arrays) -> str:
    """sha256 over the bytes (and shapes, dtypes) of the given arrays/tensors (None allowed)."""
    h = hashlib.sha256()
    for a in arrays:
        if a is None:
            h.update(b"none")
            continue
        a = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def _stage_iters(tc: TrainConfig) -> dict:
    if tc.optimizer == "adam":
        n = {"pretrain1": tc.adam_epochs, "pretrain2": tc.adam_epochs,
             "softmax": tc.softmax_max_iters, "finetune": tc.adam_finetune_epochs}
    else:
        n = {"pretrain1": tc.pretrain_iters, "pretrain2": tc.pretrain_iters,
             "softmax": tc.softmax_max_iters,
             "finetune": tc.finetune_epochs * tc.iters_per_epoch}
    if not tc.finetune:
        n["finetune"] = 0
    return n


def _as_tensor(a, dtype, device):
    if a is None:
        return None
    t = a if isinstance(a, torch.Tensor) else torch.from_numpy(np.asarray(a))
    return t.to(device=device, dtype=dtype)


SMALL_BATCH_MACS = 2e7     # below this many multiply-adds per layer-1 batch matmul, train on one thread


class _Threads:
    """Temporarily ``torch.set_num_threads(n)`` (``n`` None: leave as is)."""

    def __init__(self, n):
        self.n, self.old = n, None

    def __enter__(self):
        if self.n is not None and self.n < torch.get_num_threads():
            self.old = torch.get_num_threads()
            torch.set_num_threads(self.n)

    def __exit__(self, *exc):
        if self.old is not None:
            torch.set_num_threads(self.old)


def _train_threads(tc: TrainConfig, n: int, d: int, h: int, device) -> int | None:
    """One intra-op thread for small CPU problems (CI profile, the 61-image sample), else torch's
    default: many tiny OpenMP regions wait on a descheduled thread (docs/decisions.md, "Small
    problems train on one thread")."""
    if torch.device(device).type != "cpu":
        return None
    batch = adam_batch_size(tc, n) if tc.optimizer == "adam" else n
    return 1 if min(batch, n) * d * h < SMALL_BATCH_MACS else None


class _Build:
    """A cache entry's build function that remembers whether it ran (a cache hit leaves ``ran`` False)."""

    def __init__(self, fn: Callable[[], Any]):
        self.fn, self.ran = fn, False

    def __call__(self):
        self.ran = True
        return self.fn()


# --------------------------------------------------------------------------- the stages of Algorithm 1
def _layer1_loss(layer, x, mask, workspace, idx):
    return layer.pretrain_loss(_take(x, idx), _take(mask, idx), workspace), None


def pretrain_layer1(layer: nn.Module, x: torch.Tensor, mask: torch.Tensor, tc: TrainConfig, generator,
                    bar=None) -> StageLog:
    """Algorithm 1 step 1: layer 1 as an autoencoder of the masked input ``x (N, D)``.

    An SAE layer (Lenz) trains its weights only (no bias in pretraining), then is
    rescaled (:meth:`SAELayer.rescale_`); a BN-SAE layer 1 (the two-BN-SAE ablation)
    trains all its parameters and gets full-batch BN statistics. Leaves ``layer`` in
    eval mode.
    """
    layer.train()
    params = [layer.weight] if isinstance(layer, SAELayer) else list(layer.parameters())
    loss = partial(_layer1_loss, layer, x, mask, {})            # {}: the masked decoder's (N, D) workspaces
    driver = _make_driver(tc, params, loss, layer, x.shape[0], generator, x.device)
    log = _run_stage("pretrain1", driver, layer, _stage_iters(tc)["pretrain1"], x.shape[0], bar=bar)
    with torch.no_grad():
        if isinstance(layer, SAELayer):
            layer.rescale_(x)
        else:
            _calibrate_bn(layer, x)
    layer.eval()
    return log


def _layer2_loss(layer, h1, idx):
    return layer.pretrain_loss(_take(h1, idx)), None


def pretrain_layer2(layer: nn.Module, h1: torch.Tensor, tc: TrainConfig, generator, bar=None) -> StageLog:
    """Algorithm 1 steps 2-5: layer 2 as an autoencoder of the fixed ``h1 (N, H1)``.

    BN-SAE (eqs. 5-10) or the baselines' plain SAE; then full-batch BN statistics,
    and a plain layer is rescaled (Lenz's ``scaleAndBiasWeights`` on layer 2 too).
    Leaves ``layer`` in eval mode.
    """
    layer.train()
    driver = _make_driver(tc, list(layer.parameters()), partial(_layer2_loss, layer, h1), layer, h1.shape[0],
                          generator, h1.device)
    log = _run_stage("pretrain2", driver, layer, _stage_iters(tc)["pretrain2"], h1.shape[0], bar=bar)
    _calibrate_bn(layer, h1)
    if isinstance(layer, PlainSAELayer) and layer.cfg.rescale:
        layer.rescale_(h1)
    layer.eval()
    return log


def _softmax_held_out(problem: _SoftmaxProblem, held_out):
    problem.write_back()
    return _held_out_accuracies(problem.clf, held_out)


def _softmax_converged(tol: float, n: int, driver: _FullBatchLBFGS, loss: float, previous: float) -> bool:
    """Largest gradient entry per sample below ``tol``, or no progress since the last iteration."""
    stalled = abs(previous - loss) <= 1e-12 * max(1.0, abs(loss))
    return driver.max_abs_gradient() / n <= tol or stalled


def fit_softmax(classifier: nn.Module, h2: torch.Tensor, y: torch.Tensor, tc: TrainConfig,
                test=(None, None), val=(None, None), bar=None) -> StageLog:
    """Algorithm 1 step 6: the softmax classifier (eq. 12) on the fixed ``h2 (N, H2)``.

    The convex problem cross-entropy + ``N softmax_l2 |W|^2`` solved by float64
    full-batch L-BFGS in standardised coordinates (:class:`_SoftmaxProblem`) until the
    largest gradient entry per sample is below ``softmax_tol`` (or
    ``softmax_max_iters``), whatever ``tc.optimizer``. ``test``/``val``: ``(h2, y)``
    held-out pairs whose accuracy each row records. The stage's stats add
    ``max_grad_per_sample`` at the end.
    """
    n = y.shape[0]
    problem = _SoftmaxProblem(classifier, h2, y, tc.softmax_l2)
    driver = _FullBatchLBFGS(list(problem.parameters()), problem.loss, problem, tc.lbfgs_history)
    log = _run_stage("softmax", driver, problem, _stage_iters(tc)["softmax"], n,
                     evaluate=partial(_softmax_held_out, problem, [test, val]),
                     converged=partial(_softmax_converged, tc.softmax_tol, n), bar=bar)
    problem.write_back()
    if log.stats:
        log.stats["max_grad_per_sample"] = driver.max_abs_gradient() / n
    return log


def finetune_loss(model: EvaluationModel, x, y, tc: TrainConfig, group_reg: bool, groups, idx):
    """Cross-entropy + N l2 sum |W|^2 + N l1 |W1|, |W2| + N g L_W(W1) on the rows ``idx``."""
    xx, yy = _take(x, idx), _take(y, idx)
    n = yy.shape[0]
    logits = model(xx)                                         # (n, 2)
    loss = F.cross_entropy(logits, yy, reduction="sum")
    for W in _weights(model):
        loss = loss + n * tc.finetune_l2 * W.square().sum()
    group = n * tc.finetune_group_weight if group_reg else 0.0
    if tc.finetune_weight_l1 or group:
        loss = loss + weight_penalty(model.layer1.weight, n * tc.finetune_weight_l1, group, groups,
                                     tc.finetune_group_s, tc.finetune_group_beta)
    if tc.finetune_weight_l1:
        loss = loss + weight_l1(model.layer2.weight, n * tc.finetune_weight_l1)
    return loss, _accuracy(logits.detach(), yy)


def _finetune_held_out(model: EvaluationModel, held_out):
    model.eval()
    acc = _held_out_accuracies(model, held_out)
    model.train()
    return acc


def finetune(model: EvaluationModel, data: TrainData, tc: TrainConfig, generator, group_reg: bool,
             bar=None) -> StageLog:
    """Fine-tuning (Lenz; Algorithm 1's last step): all layers jointly on ``data`` (tensors),
    cross-entropy + small L2 / L1 and, with ``group_reg``, L_W (s = 300, beta = 5e4) on W1.

    Nothing happens (empty log) where ``tc`` has no fine-tuning iterations; else the BN
    statistics are recomputed on the full training set at the end.
    """
    n_iter = _stage_iters(tc)["finetune"]
    if n_iter <= 0:
        return StageLog()
    x, y = data.x, data.y
    model.train()
    loss = partial(finetune_loss, model, x, y, tc, group_reg, getattr(model.layer1, "groups", 7))
    driver = _make_driver(tc, list(model.parameters()), loss, model, x.shape[0], generator, x.device,
                          tc.adam_finetune_lr)
    log = _run_stage("finetune", driver, model, n_iter, x.shape[0],
                     evaluate=partial(_finetune_held_out, model, [(data.x_test, data.y_test),
                                                                  (data.x_val, data.y_val)]), bar=bar)
    with torch.no_grad():
        _calibrate_bn(model.layer1, x)
        model.layer1.eval()
        _calibrate_bn(model.layer2, model.layer1(x))
    return log


# --------------------------------------------------------------------------- layer-1 cache
def _layer1_key(variant, model: EvaluationModel, seed, sae, bnsae, tc, x, mask) -> dict:
    """What layer 1's training depends on: its kind (and reading), L_W, seed, configs, sizes, x and mask."""
    kind1, reg1, _ = VARIANT_SPEC[parse_method(variant)[0]]
    r1, _ = layer_readings(variant, model.meta["in_features"], model.meta["hidden"][0])
    return _cache.make_key("train", kind=kind1, group_reg=reg1, reading=r1, seed=seed, sae=asdict(sae),
                           bnsae=asdict(bnsae) if kind1 == "bnsae" else None, train=train_key(tc),
                           hidden=model.meta["hidden"], data=data_fingerprint(x, mask))


def _save_layer1(obj: dict, path) -> None:
    with open(path, "wb") as fh:
        torch.save(obj, fh)


def _load_layer1(path) -> dict:
    with open(path, "rb") as fh:
        return torch.load(io.BytesIO(fh.read()), map_location="cpu", weights_only=True)


def _layer1_entry(layer, x, mask, tc, generator, bar) -> dict:
    """Train layer 1 here (:func:`pretrain_layer1`) and describe it for the layer-1 cache."""
    ts = time.perf_counter()
    log = pretrain_layer1(layer, x, mask, tc, generator, bar)
    return {"state_dict": {k: v.detach().cpu().clone() for k, v in layer.state_dict().items()},
            "generator": generator.get_state(), "rows": json.dumps(log.rows),
            "stats": json.dumps(log.stats), "seconds": time.perf_counter() - ts}


def _pretrain_layer1_cached(variant, model: EvaluationModel, data: TrainData, prof: Profile, seed, generator,
                            bar) -> tuple[StageLog, float]:
    """:func:`pretrain_layer1` through the layer-1 cache: ``(log, seconds)``, where ``seconds`` is
    the cached stage's wall time on a hit (0 when trained here: the caller's clock has it).
    On a hit layer 1 and ``generator`` resume as if the stage had run here."""
    x, mask = data.pretraining_rows()
    build = _Build(partial(_layer1_entry, model.layer1, x, mask, prof.train, generator, bar))
    got = _cache.cached("layer1", _layer1_key(variant, model, seed, prof.sae, prof.bnsae, prof.train, x, mask),
                        "pt", build, _save_layer1, _load_layer1)
    log = StageLog([tuple(r) for r in json.loads(got["rows"])], json.loads(got["stats"]))
    if build.ran:
        return log, 0.0
    model.layer1.load_state_dict(got["state_dict"])
    model.layer1.eval()
    generator.set_state(got["generator"])
    if bar is not None:
        bar.update(len(log.rows))
    log.stats["from_cache"] = True
    return log, float(got["seconds"])


# --------------------------------------------------------------------------- Algorithm 1
def _history(logs: list[StageLog]) -> pd.DataFrame:
    """The stages' rows in order, ``iteration`` numbered across stages from 1."""
    rows, done = [], 0
    for log in logs:
        rows += [(r[0], done + r[1], *r[2:]) for r in log.rows]
        done += len(log.rows)
    return pd.DataFrame(rows, columns=HISTORY_COLUMNS)


def with_symmetries(data: TrainData, tc: TrainConfig, cfg: FeatureConfig | None = None) -> TrainData:
    """``data`` with its training rows followed by their transforms ``tc.symmetries`` (labels
    repeated; the unlabelled rows likewise; held-out sets unchanged) where ``tc.symmetry_train``,
    else ``data`` itself.

    ``data.x`` are network inputs: the copies are exactly the network inputs of the transformed
    features when the whitener is invariant under the transforms, as
    :class:`bnsae.estimators.NetworkEstimator` fits it (on the same copies)."""
    kinds = check_symmetries(tc.symmetries)
    if not tc.symmetry_train or not kinds:
        return data
    x, mask = symmetric_copies(data.x, data.mask, kinds, cfg)
    reps = 1 + len(kinds)
    y = data.y.repeat(reps) if torch.is_tensor(data.y) else np.tile(np.asarray(data.y), reps)
    unl = {}
    if data.x_unlabelled is not None:
        unl = dict(zip(("x_unlabelled", "mask_unlabelled"),
                       symmetric_copies(data.x_unlabelled, data.mask_unlabelled, kinds, cfg)))
    return dataclasses.replace(data, x=x, mask=mask, y=y, **unl)


def train_key(tc: TrainConfig) -> dict:
    """The training config as it enters model cache keys: all of it but ``symmetry_test``,
    which changes how a trained network scores, not what training computes (fields at their
    unset default left out, :func:`bnsae.config.as_dict`)."""
    d = _config.as_dict(tc)
    d.pop("symmetry_test", None)
    return d


def algorithm1(variant: str, data: TrainData, prof: Profile | None = None, seed: int | None = None, device=None,
               progress: bool = True, layer1_cache: bool = False) -> TrainResult:
    """Train ``variant`` (a name of :data:`bnsae.models.VARIANTS`, optionally ``:reading``) by
    Algorithm 1 on ``data`` with the configs of ``prof`` (default: the active profile;
    override one with ``dataclasses.replace(prof, train=...)``).

    ``seed`` (default ``prof.train.seed``) fixes initialisation and mini-batch order.
    ``layer1_cache``: take layer 1 from (or put it into) the layer-1 cache (module doc).
    The training rows are those of :func:`with_symmetries` (``prof.train.symmetry_train``).
    """
    prof = prof or _config.profile()
    tc = prof.train
    variant = canonical_method(variant)
    seed = tc.seed if seed is None else seed
    device = torch.device(device) if device is not None else _config.device()
    data = with_symmetries(data, tc, prof.features)
    n, d = np.shape(data.x)[0], np.shape(data.x)[1]
    with _Threads(_train_threads(tc, n, d, prof.sae.hidden, device)):
        t0 = time.perf_counter()
        data = data.to(device)
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        model = build_model(variant, d, sae=prof.sae, bnsae=prof.bnsae, plain_sae=prof.plain_sae,
                            generator=gen).to(device)
        bar = tqdm(total=sum(_stage_iters(tc).values()), desc=variant, disable=not progress, leave=False)

        # step 1: layer 1 on the masked input (the labelled rows, then any unlabelled ones)
        x_pre, mask_pre = data.pretraining_rows()
        if layer1_cache:
            log1, l1_seconds = _pretrain_layer1_cached(variant, model, data, prof, seed, gen, bar)
        else:
            log1, l1_seconds = pretrain_layer1(model.layer1, x_pre, mask_pre, tc, gen, bar), 0.0
        # steps 2-5: layer 2 on h1 of the same rows
        with torch.no_grad():
            h1_pre = model.layer1(x_pre)                                       # (N + U, H1)
        log2 = pretrain_layer2(model.layer2, h1_pre, tc, gen, bar)
        # step 6: softmax on the fixed h2 of the labelled rows
        with torch.no_grad():
            h1 = h1_pre[:data.x.shape[0]]                                      # (N, H1)
            h2 = model.layer2(h1)                                              # (N, H2)
            held_out = [(model.layer2(model.layer1(x)) if x is not None else None, y)
                        for x, y in ((data.x_test, data.y_test), (data.x_val, data.y_val))]
        log3 = fit_softmax(model.classifier, h2, data.y, tc, *held_out, bar=bar)
        # fine-tuning: all layers jointly
        log4 = finetune(model, data, tc, gen, VARIANT_SPEC[parse_method(variant)[0]][1], bar)
        bar.close()

        model.eval().cpu()
        logs = {"pretrain1": log1, "pretrain2": log2, "softmax": log3, "finetune": log4}
        stats = {stage: log.stats for stage, log in logs.items() if log.stats}
        seconds = time.perf_counter() - t0 + l1_seconds
    cfg = {"variant": variant, "seed": seed, "n_train": n, "in_features": d,
           "n_unlabelled": 0 if data.x_unlabelled is None else int(data.x_unlabelled.shape[0]),
           "sae": asdict(prof.sae), "bnsae": asdict(prof.bnsae), "plain_sae": asdict(prof.plain_sae),
           "train": asdict(tc)}
    return TrainResult(model, _history(list(logs.values())), seconds, cfg, stats)


# --------------------------------------------------------------------------- cache
def _save_result(res: TrainResult, path) -> None:
    payload = model_payload(res.model)
    payload["history"] = res.history.to_json(orient="split")
    payload["meta"] = json.dumps({"seconds": res.seconds, "config": res.config, "stats": res.stats},
                                 default=str)
    with open(path, "wb") as fh:
        torch.save(payload, fh)


def _load_result(path) -> TrainResult:
    with open(path, "rb") as fh:
        payload = torch.load(io.BytesIO(fh.read()), map_location="cpu", weights_only=True)
    model = model_from_payload(payload)
    history = pd.read_json(io.StringIO(payload["history"]), orient="split")
    history = history.reindex(columns=HISTORY_COLUMNS)
    meta = json.loads(payload["meta"])
    return TrainResult(model, history, meta["seconds"], meta["config"], meta["stats"], from_cache=True)


def algorithm1_cached(variant: str, data: TrainData, prof: Profile | None = None, seed: int | None = None,
                      device=None, progress: bool = True, key=None, refresh: bool = False) -> TrainResult:
    """:func:`algorithm1` (with the layer-1 cache) through ``bnsae.cache.cached(kind="models")``.

    The cache key holds the variant, seed, every config and a sha256 of the
    training (and test/validation) arrays, plus the caller's ``key`` (any
    JSON-able extra, e.g. a split name). A hit returns ``from_cache=True``.
    """
    prof = prof or _config.profile()
    seed = prof.train.seed if seed is None else seed
    variant = canonical_method(variant)
    full_key = _cache.make_key("train", variant=variant, seed=seed, sae=asdict(prof.sae),
                               bnsae=asdict(prof.bnsae), plain_sae=asdict(prof.plain_sae),
                               train=train_key(prof.train), data=data.fingerprint(), extra=key)
    build = _Build(partial(algorithm1, variant, data, prof, seed, device, progress, layer1_cache=True))
    res = _cache.cached("models", full_key, "pt", build, _save_result, _load_result, refresh=refresh)
    res.from_cache = not build.ran
    return res


# --------------------------------------------------------------------------- keyword forms
def with_configs(prof: Profile | None = None, sae: SAEConfig | None = None, bnsae: BNSAEConfig | None = None,
                 plain_sae: PlainSAEConfig | None = None, train: TrainConfig | None = None) -> Profile:
    """``prof`` (default: the active profile) with the given network configs in place of its own."""
    prof = prof or _config.profile()
    over = {k: v for k, v in dict(sae=sae, bnsae=bnsae, plain_sae=plain_sae, train=train).items() if v is not None}
    return dataclasses.replace(prof, **over) if over else prof


def train_model(variant: str, x_train, mask_train, y_train, x_test=None, y_test=None, x_val=None, y_val=None,
                prof=None, sae: SAEConfig | None = None, bnsae: BNSAEConfig | None = None,
                plain_sae: PlainSAEConfig | None = None, train: TrainConfig | None = None,
                seed: int | None = None, device=None, progress: bool = True,
                layer1_cache: bool = False) -> TrainResult:
    """:func:`algorithm1` with the arrays and configs as separate arguments (explicit configs
    override the profile's)."""
    return algorithm1(variant, TrainData(x_train, mask_train, y_train, x_test, y_test, x_val, y_val),
                      with_configs(prof, sae, bnsae, plain_sae, train), seed, device, progress, layer1_cache)


def train_cached(variant: str, x_train, mask_train, y_train, x_test=None, y_test=None, x_val=None, y_val=None,
                 prof=None, sae: SAEConfig | None = None, bnsae: BNSAEConfig | None = None,
                 plain_sae: PlainSAEConfig | None = None, train: TrainConfig | None = None,
                 seed: int | None = None, device=None, progress: bool = True, key=None,
                 refresh: bool = False) -> TrainResult:
    """:func:`algorithm1_cached` with the arrays and configs as separate arguments."""
    return algorithm1_cached(variant, TrainData(x_train, mask_train, y_train, x_test, y_test, x_val, y_val),
                             with_configs(prof, sae, bnsae, plain_sae, train), seed, device, progress, key, refresh)
