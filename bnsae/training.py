"""Algorithm 1 of Shao et al. (with Lenz's schedule): greedy layer-wise training.

1. ``pretrain1``: layer 1 as an autoencoder of the masked input (Algorithm 1
   step 1; SAE: Lenz's cost with L_W, then :meth:`SAELayer.rescale_`).
2. ``pretrain2``: layer 2 as an autoencoder of ``h1`` (steps 2-5; BN-SAE with
   gamma, beta, or the plain SAE of the baselines).
   A plain layer 2 (baselines) is then rescaled like layer 1
   (:meth:`PlainSAELayer.rescale_`, Lenz's ``scaleAndBiasWeights`` on both layers).
3. ``softmax``: the classifier on the fixed ``h2`` (step 6), cross-entropy +
   L2 1e-6 N: a strictly convex problem, solved to convergence by full-batch
   L-BFGS whatever ``TrainConfig.optimizer`` is (Lenz uses L-BFGS here), in
   float64 on column-standardised ``h2`` (a change of variables, not of the
   problem: the penalty is on the original weights), until the largest
   gradient entry per sample is below ``softmax_tol`` or ``softmax_max_iters``.
4. ``finetune`` (optional): all layers jointly, cross-entropy + small L2/L1
   and L_W (s = 300, beta = 5e4), ``finetune_epochs x iters_per_epoch``
   iterations (L-BFGS) or ``adam_finetune_epochs`` at ``adam_finetune_lr``.

Layer 1 is the same for every variant sharing its kind (e.g. ``sae-reg``,
``sae+bnsae`` and each ``sae+bnsae:<reading>``: the initialisation of
layer 1 is drawn first from the seeded generator, and its stage sees only
``x`` and ``mask``), so :func:`train_cached` trains it once and caches it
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

The history has one row per iteration (L-BFGS) or epoch (Adam): ``stage``,
``iteration`` (global), ``loss``, ``train_acc``, ``test_acc``, ``val_acc``
(accuracies NaN during pretraining, or where the set is absent) - the data of
the paper's Fig. 8. Batch-norm running statistics are set to the full
training set's statistics at the end of each stage, so the model in eval mode
reproduces the training-mode output on the training set.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm.auto import tqdm

from . import cache as _cache
from . import config as _config
from .config import BNSAEConfig, PlainSAEConfig, SAEConfig, TrainConfig
from .models import (VARIANT_SPEC, EvaluationModel, PlainSAELayer, SAELayer, build_model,
                     canonical_method, layer_readings, model_from_payload, model_payload, parse_method)
from .penalties import weight_l1, weight_penalty

HISTORY_COLUMNS = ["stage", "iteration", "loss", "train_acc", "test_acc", "val_acc"]
TRAIN_VERSION = 3     # bump when training code changes results (model cache key); 3: L-BFGS softmax, layer-2 rescale, fused Adam


@dataclass
class TrainResult:
    model: EvaluationModel                      # eval mode, on CPU
    history: pd.DataFrame                       # one row per iteration (see module doc)
    seconds: float                              # wall time of training
    config: dict                                # variant, seed and every config used
    stats: dict = field(default_factory=dict)   # function evaluations / FLOP counts per stage
    from_cache: bool = False


# --------------------------------------------------------------------------- optimiser drivers
def _bn_modules(model: nn.Module) -> list[nn.BatchNorm1d]:
    return [m for m in model.modules() if isinstance(m, nn.BatchNorm1d)]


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
        self.cache: list[tuple] = []
        self.cache_size = cache_size
        self.evals = 0

    def _flat(self):
        return torch.cat([p.detach().reshape(-1) for p in self.params])

    def _lookup(self, flat):
        for entry in reversed(self.cache):
            if torch.equal(entry[0], flat):
                return entry
        return None

    def _restore(self, entry):
        for p, g in zip(self.params, entry[2]):
            if p.grad is None:
                p.grad = g.clone()
            else:
                p.grad.copy_(g)
        for b, v in zip(self.buffers, entry[3]):
            b.copy_(v)

    def _evaluate(self):
        flat = self._flat()
        entry = self._lookup(flat)
        if entry is not None:
            self._restore(entry)
            return entry
        for p in self.params:
            p.grad = None
        loss, correct = self.loss_fn(None)
        loss.backward()
        self.evals += 1
        entry = (flat, float(loss.detach()), [p.grad.detach().clone() if p.grad is not None else torch.zeros_like(p)
                                     for p in self.params],
                 [b.detach().clone() for b in self.buffers],
                 int(correct) if correct is not None else None)
        self.cache.append(entry)
        del self.cache[:-self.cache_size]
        return entry

    def iteration(self) -> tuple[float, int | None]:
        """One L-BFGS iteration; returns (loss, correct training predictions) at the new point."""
        self.opt.step(lambda: self._evaluate()[1])
        entry = self._evaluate()          # the accepted point: a cache hit, restores its BN buffers
        return entry[1], entry[4]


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


def _make_driver(tc: TrainConfig, params, loss_fn, model, n, generator, device, lr=None):
    if tc.optimizer == "lbfgs":
        return _FullBatchLBFGS(params, loss_fn, model, tc.lbfgs_history)
    if tc.optimizer == "adam":
        return _MiniBatchAdam(params, loss_fn, n, adam_batch_size(tc, n), tc.adam_lr if lr is None else lr,
                              generator, device)
    raise ValueError(f"unknown optimizer {tc.optimizer!r} (use 'lbfgs' or 'adam')")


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


def _resolve_configs(prof, sae, bnsae, plain_sae, train):
    prof = prof or _config.profile()
    return (sae or prof.sae, bnsae or prof.bnsae, plain_sae or prof.plain_sae, train or prof.train)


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
    """One thread for small CPU problems (CI profile, the 61-image sample).

    Measured on this 2-core machine while other jobs loaded it (load 2-5), CI
    profile (433 x 4032, 64-64, batches of 18): one thread 1.2-2.2 s per
    variant; two threads 2.9-36 s (OpenMP regions of a few microseconds each
    wait for a descheduled thread). Results do not depend on it beyond
    float rounding.
    """
    if torch.device(device).type != "cpu":
        return None
    batch = adam_batch_size(tc, n) if tc.optimizer == "adam" else n
    return 1 if min(batch, n) * d * h < SMALL_BATCH_MACS else None


# --------------------------------------------------------------------------- Algorithm 1
def train_model(variant: str, x_train, mask_train, y_train, x_test=None, y_test=None, x_val=None, y_val=None,
                prof=None, sae: SAEConfig | None = None, bnsae: BNSAEConfig | None = None,
                plain_sae: PlainSAEConfig | None = None, train: TrainConfig | None = None,
                seed: int | None = None, device=None, progress: bool = True,
                layer1_cache: bool = False) -> TrainResult:
    """Train ``variant`` by Algorithm 1 on ``x_train (N, D)``, ``mask_train (N, D)``, ``y_train (N,)``.

    Explicit configs override the profile's. ``seed`` (default
    ``train.seed``) fixes initialisation and mini-batch order.
    ``layer1_cache``: take layer 1 from (or put it into) the layer-1 cache
    (module doc).
    """
    sae, bnsae, plain_sae, tc = _resolve_configs(prof, sae, bnsae, plain_sae, train)
    device = torch.device(device) if device is not None else _config.device()
    n, d = np.shape(x_train)[0], np.shape(x_train)[1]
    with _Threads(_train_threads(tc, n, d, sae.hidden, device)):
        return _train_model(canonical_method(variant), x_train, mask_train, y_train, x_test, y_test, x_val, y_val,
                            sae, bnsae, plain_sae, tc, seed, device, progress, layer1_cache)


def _layer1_key(variant, model: EvaluationModel, seed, sae, bnsae, tc, x, mask) -> dict:
    """What layer 1's training depends on: its kind (and reading), L_W, seed, configs, sizes, x and mask."""
    kind1, reg1, _ = VARIANT_SPEC[parse_method(variant)[0]]
    r1, _ = layer_readings(variant, model.meta["in_features"], model.meta["hidden"][0])
    return {"kind": kind1, "group_reg": reg1, "reading": r1, "seed": seed, "sae": asdict(sae),
            "bnsae": asdict(bnsae) if kind1 == "bnsae" else None, "train": asdict(tc),
            "hidden": model.meta["hidden"],
            "data": data_fingerprint(x, mask), "code": TRAIN_VERSION}


def _save_layer1(obj: dict, path) -> None:
    with open(path, "wb") as fh:
        torch.save(obj, fh)


def _load_layer1(path) -> dict:
    with open(path, "rb") as fh:
        return torch.load(io.BytesIO(fh.read()), map_location="cpu", weights_only=True)


def _train_model(variant, x_train, mask_train, y_train, x_test, y_test, x_val, y_val,
                 sae, bnsae, plain_sae, tc, seed, device, progress, layer1_cache=False) -> TrainResult:
    seed = tc.seed if seed is None else seed
    t0 = time.perf_counter()

    f32 = torch.float32
    x = _as_tensor(x_train, f32, device)                 # (N, D)
    mask = _as_tensor(mask_train, f32, device)           # (N, D)
    y = _as_tensor(y_train, torch.long, device)          # (N,)
    xt, yt = _as_tensor(x_test, f32, device), _as_tensor(y_test, torch.long, device)
    xv, yv = _as_tensor(x_val, f32, device), _as_tensor(y_val, torch.long, device)
    N, D = x.shape

    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = build_model(variant, D, sae=sae, bnsae=bnsae, plain_sae=plain_sae, generator=gen).to(device)
    kind1, reg1, kind2 = VARIANT_SPEC[parse_method(variant)[0]]
    iters = _stage_iters(tc)
    rows: list[tuple] = []
    stats: dict = {}
    bar = tqdm(total=sum(iters.values()), desc=variant, disable=not progress, leave=False)
    counter = [0]
    nan = float("nan")

    def run_stage(stage, params, loss_fn, n_iter, eval_fn=None, driver=None, converged=None, lr=None):
        if n_iter <= 0:
            return
        full_batch = tc.optimizer == "lbfgs" or driver is not None
        old_mom = _set_bn_momentum(model, 1.0 if full_batch else None)
        if driver is None:
            driver = _make_driver(tc, params, loss_fn, model, N, gen, device, lr)
        ts = time.perf_counter()
        done = 0
        for _ in range(n_iter):
            loss, correct = driver.iteration()
            done += 1
            counter[0] += 1
            tr = te = va = nan
            if correct is not None:
                tr = correct / N
                te, va = eval_fn() if eval_fn is not None else (nan, nan)
            rows.append((stage, counter[0], loss, tr, te, va))
            bar.update(1)
            bar.set_postfix(stage=stage, loss=f"{loss:.4g}")
            if converged is not None and converged(driver, loss):
                break
        for bn, m in zip(_bn_modules(model), old_mom):
            bn.momentum = m
        stats[stage] = {"evals": driver.evals, "seconds": time.perf_counter() - ts, "iters": done}

    ws: dict = {}                                          # (N, D) workspaces of the masked decoder

    # ---- step 1: layer 1 -------------------------------------------------------------------
    l1 = model.layer1
    l1_seconds = 0.0                                   # layer-1 time when it came from the layer-1 cache

    def step1():
        n_rows = len(rows)
        l1.train()
        p1 = [l1.weight] if isinstance(l1, SAELayer) else list(l1.parameters())   # Lenz: no bias in pretraining

        def loss1(idx):
            return l1.pretrain_loss(_take(x, idx), _take(mask, idx), ws), None

        ts = time.perf_counter()
        run_stage("pretrain1", p1, loss1, iters["pretrain1"])
        with torch.no_grad():
            if isinstance(l1, SAELayer):
                l1.rescale_(x)
            else:
                _calibrate_bn(l1, x)
        return {"state_dict": {k: v.detach().cpu().clone() for k, v in l1.state_dict().items()},
                "generator": gen.get_state(), "rows": json.dumps(rows[n_rows:]),
                "stats": json.dumps(stats.get("pretrain1", {})), "seconds": time.perf_counter() - ts}

    if layer1_cache:
        built = []
        got = _cache.cached("layer1", _layer1_key(variant, model, seed, sae, bnsae, tc, x, mask), "pt",
                            lambda: built.append(True) or step1(), _save_layer1, _load_layer1)
        if not built:                                  # resume as if layer 1 had been trained here
            l1.load_state_dict(got["state_dict"])
            gen.set_state(got["generator"])
            for r in json.loads(got["rows"]):
                rows.append(tuple(r))
            counter[0] += len(json.loads(got["rows"]))
            bar.update(len(json.loads(got["rows"])))
            stats["pretrain1"] = dict(json.loads(got["stats"]), from_cache=True)
            l1_seconds = float(got["seconds"])
    else:
        step1()
    l1.eval()

    # ---- steps 2-5: layer 2 on h1 ------------------------------------------------------------
    with torch.no_grad():
        h1 = l1(x)                                         # (N, H1)
    l2 = model.layer2
    l2.train()

    def loss2(idx):
        return l2.pretrain_loss(_take(h1, idx)), None

    run_stage("pretrain2", list(l2.parameters()), loss2, iters["pretrain2"])
    _calibrate_bn(l2, h1)
    if isinstance(l2, PlainSAELayer) and l2.cfg.rescale:
        l2.rescale_(h1)                                    # Lenz: scaleAndBiasWeights on layer 2 too
    l2.eval()

    # ---- step 6: softmax on the fixed h2 -------------------------------------------------------
    with torch.no_grad():
        h2 = l2(h1)                                        # (N, H2)
        h2t = model.layer2(model._h1(xt, None)) if xt is not None else None
        h2v = model.layer2(model._h1(xv, None)) if xv is not None else None
    clf = model.classifier
    problem = _SoftmaxProblem(clf, h2, y, tc.softmax_l2)
    last = [float("inf")]

    @torch.no_grad()
    def eval3():
        problem.write_back()
        te = float(_accuracy(clf(h2t), yt)) / len(yt) if h2t is not None else nan
        va = float(_accuracy(clf(h2v), yv)) / len(yv) if h2v is not None else nan
        return te, va

    def converged3(driver, loss):
        g = driver._evaluate()[2]                          # gradient at the accepted point (cache hit)
        gmax = max(float(t.abs().max()) for t in g) / N
        stalled = abs(last[0] - loss) <= 1e-12 * max(1.0, abs(loss))
        last[0] = loss
        return gmax <= tc.softmax_tol or stalled

    driver3 = _FullBatchLBFGS(list(problem.parameters()), problem.loss, problem, tc.lbfgs_history)
    run_stage("softmax", None, None, iters["softmax"], eval3, driver=driver3, converged=converged3)
    problem.write_back()
    stats["softmax"]["max_grad_per_sample"] = max(float(t.abs().max()) for t in driver3._evaluate()[2]) / N

    # ---- fine-tuning: all layers jointly --------------------------------------------------------
    if iters["finetune"] > 0:
        model.train()
        groups = getattr(model.layer1, "groups", 7)

        def loss4(idx):
            xx, yy = _take(x, idx), _take(y, idx)
            n = yy.shape[0]
            logits = model(xx)                             # (n, 2)
            loss = F.cross_entropy(logits, yy, reduction="sum")
            for W in _weights(model):
                loss = loss + n * tc.finetune_l2 * W.square().sum()
            group = n * tc.finetune_group_weight if reg1 else 0.0
            if tc.finetune_weight_l1 or group:
                loss = loss + weight_penalty(model.layer1.weight, n * tc.finetune_weight_l1, group, groups,
                                             tc.finetune_group_s, tc.finetune_group_beta)
            if tc.finetune_weight_l1:
                loss = loss + weight_l1(model.layer2.weight, n * tc.finetune_weight_l1)
            return loss, _accuracy(logits.detach(), yy)

        @torch.no_grad()
        def eval4():
            model.eval()
            te = float(_accuracy(model(xt), yt)) / len(yt) if xt is not None else nan
            va = float(_accuracy(model(xv), yv)) / len(yv) if xv is not None else nan
            model.train()
            return te, va

        run_stage("finetune", list(model.parameters()), loss4, iters["finetune"], eval4, lr=tc.adam_finetune_lr)
        with torch.no_grad():
            _calibrate_bn(model.layer1, x)
            model.layer1.eval()
            _calibrate_bn(model.layer2, model._h1(x, None))
    bar.close()
    ws.clear()
    model.eval().cpu()
    history = pd.DataFrame(rows, columns=HISTORY_COLUMNS)
    seconds = time.perf_counter() - t0 + l1_seconds
    cfg = {"variant": variant, "seed": seed, "n_train": N, "in_features": D,
           "sae": asdict(sae), "bnsae": asdict(bnsae), "plain_sae": asdict(plain_sae), "train": asdict(tc)}
    return TrainResult(model, history, seconds, cfg, stats)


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


def train_cached(variant: str, x_train, mask_train, y_train, x_test=None, y_test=None, x_val=None, y_val=None,
                 prof=None, sae: SAEConfig | None = None, bnsae: BNSAEConfig | None = None,
                 plain_sae: PlainSAEConfig | None = None, train: TrainConfig | None = None,
                 seed: int | None = None, device=None, progress: bool = True, key=None,
                 refresh: bool = False) -> TrainResult:
    """:func:`train_model` through ``bnsae.cache.cached(kind="models")``.

    The cache key holds the variant, seed, every config and a sha256 of the
    training (and test/validation) arrays, plus the caller's ``key`` (any
    JSON-able extra, e.g. a split name). A hit returns ``from_cache=True``.
    """
    sae, bnsae, plain_sae, tc = _resolve_configs(prof, sae, bnsae, plain_sae, train)
    seed = tc.seed if seed is None else seed
    variant = canonical_method(variant)
    full_key = {"variant": variant, "seed": seed, "sae": asdict(sae), "bnsae": asdict(bnsae),
                "plain_sae": asdict(plain_sae), "train": asdict(tc),
                "data": data_fingerprint(x_train, mask_train, y_train, x_test, y_test, x_val, y_val),
                "extra": key, "code": TRAIN_VERSION}

    built = []

    def build():
        built.append(True)
        return train_model(variant, x_train, mask_train, y_train, x_test, y_test, x_val, y_val,
                           sae=sae, bnsae=bnsae, plain_sae=plain_sae, train=tc, seed=seed,
                           device=device, progress=progress, layer1_cache=True)

    res = _cache.cached("models", full_key, "pt", build, _save_result, _load_result, refresh=refresh)
    res.from_cache = not built
    return res
