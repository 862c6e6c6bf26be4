"""Algorithm 1 (bnsae.training) on small constructed problems."""
import dataclasses

import numpy as np
import pytest
import torch

from bnsae import models as M
from bnsae import training as T
from bnsae.config import BNSAEConfig, PlainSAEConfig, SAEConfig, TrainConfig

SMALL = dict(sae=SAEConfig(hidden=16), bnsae=BNSAEConfig(hidden=12), plain_sae=PlainSAEConfig(hidden=12),
             train=TrainConfig(optimizer="lbfgs", pretrain_iters=8, softmax_epochs=2, finetune_epochs=1, iters_per_epoch=5))


def planted(n=400, d=4032, seed=0, strength=1.0):
    g = torch.Generator().manual_seed(seed)
    y = (torch.arange(n) % 2).long()[torch.randperm(n, generator=g)]
    direction = torch.randn(d, generator=g)
    direction /= direction.norm()
    mask = (torch.rand(n, d, generator=g) > 0.2).float()
    x = torch.randn(n, d, generator=g) * 0.5 + strength * 8.0 * (2.0 * y[:, None] - 1) * direction
    return x * mask, mask, y


pytestmark = pytest.mark.usefixtures("one_torch_thread")   # tiny tensors: see conftest


QUICK = dict(SMALL, train=TrainConfig(optimizer="lbfgs", pretrain_iters=3, softmax_epochs=1, iters_per_epoch=3, finetune=False))


@pytest.fixture(scope="module")
def data():
    x, mask, y = planted(500)
    return dict(x_train=x[:400], mask_train=mask[:400], y_train=y[:400], x_test=x[400:], y_test=y[400:])


@pytest.fixture(scope="module")
def trained(data):
    return {v: T.train_model(v, **data, **SMALL, seed=0, device="cpu", progress=False) for v in M.VARIANTS}


@pytest.mark.parametrize("variant", M.VARIANTS)
def test_each_variant_learns_planted_signal(trained, data, variant):
    res = trained[variant]
    model = res.model
    assert not model.training and next(model.parameters()).device.type == "cpu"
    acc = (model.predict(data["x_test"]) == data["y_test"]).float().mean().item()
    assert acc > 0.9, acc
    h = res.history
    assert list(h.columns) == T.HISTORY_COLUMNS
    assert h.iteration.tolist() == list(range(1, len(h) + 1))
    n_pre = 2 * SMALL["train"].pretrain_iters
    n_soft = int((h.stage == "softmax").sum())
    assert 1 <= n_soft <= SMALL["train"].softmax_max_iters and res.stats["softmax"]["iters"] == n_soft
    assert h.stage.tolist() == ["pretrain1"] * 8 + ["pretrain2"] * 8 + ["softmax"] * n_soft + ["finetune"] * 5
    assert h.iloc[:n_pre].train_acc.isna().all() and h.iloc[:n_pre].test_acc.isna().all()
    sup = h.iloc[n_pre:]
    assert sup.train_acc.notna().all() and sup.test_acc.notna().all() and sup.val_acc.isna().all()
    # the last history test accuracy is the returned model's test accuracy
    assert h.test_acc.iloc[-1] == pytest.approx(acc)
    assert np.isfinite(h.loss).all()
    # pretraining decreases the layer-1 objective
    assert h[h.stage == "pretrain1"].loss.iloc[-1] < h[h.stage == "pretrain1"].loss.iloc[0]
    assert res.seconds > 0 and res.config["variant"] == variant


def test_sae_layer1_rescaled(trained, data):
    l1 = trained["sae+bnsae"].model.layer1
    with torch.no_grad():
        pre = data["x_train"] @ l1.weight.T
    # fine-tuning moves the weights a little; the rescale targets still hold roughly
    assert pre.std(0).mean().item() == pytest.approx(1.5, rel=0.2)
    assert l1(data["x_train"]).mean().item() == pytest.approx(0.15, abs=0.05)


def test_bn_running_stats_are_full_training_set_stats(trained, data):
    model = trained["sae+bnsae"].model
    x = data["x_train"]
    with torch.no_grad():
        h1 = model.layer1(x)
        a = model.layer2.preactivation(h1)
    torch.testing.assert_close(model.layer2.bn.running_mean, a.mean(0), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(model.layer2.bn.running_var, a.var(0), rtol=1e-3, atol=1e-6)


def test_same_seed_same_result_other_seed_differs(trained, data):
    again = T.train_model("sae+bnsae", **data, **SMALL, seed=0, device="cpu", progress=False)
    ref = trained["sae+bnsae"]
    for k, v in ref.model.state_dict().items():
        assert torch.equal(v, again.model.state_dict()[k]), k
    assert ref.history.loss.tolist() == again.history.loss.tolist()
    other = T.train_model("sae+bnsae", **data, **QUICK, seed=1, device="cpu", progress=False)
    assert not torch.equal(ref.model.layer1.weight, other.model.layer1.weight)


def test_adam_path_learns(data):
    cfg = dict(SMALL, train=TrainConfig(optimizer="adam", adam_epochs=3, adam_softmax_epochs=5,
                                        adam_finetune_epochs=2, adam_batch=100, adam_lr=3e-3))
    res = T.train_model("sae+bnsae", **data, **cfg, seed=0, device="cpu", progress=False)
    counts = res.history.stage.value_counts().to_dict()
    assert {k: counts[k] for k in ("pretrain1", "pretrain2", "finetune")} == {"pretrain1": 3, "pretrain2": 3,
                                                                              "finetune": 2}
    assert counts["softmax"] >= 1          # L-BFGS to convergence, whatever the optimizer
    acc = (res.model.predict(data["x_test"]) == data["y_test"]).float().mean().item()
    assert acc > 0.9
    assert res.stats["pretrain1"]["evals"] == 3      # one full-data pass per epoch


def test_no_finetune_and_validation_column(data):
    cfg = QUICK
    res = T.train_model("sae-l1", data["x_train"], data["mask_train"], data["y_train"],
                        x_val=data["x_test"], y_val=data["y_test"], **cfg, progress=False, device="cpu")
    h = res.history
    assert "finetune" not in set(h.stage)
    assert h[h.stage == "softmax"].val_acc.notna().all() and h.test_acc.isna().all()


def test_train_cached_loads_instead_of_retraining(data, tmp_path, monkeypatch):
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))
    calls = []
    real = T.train_model

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(T, "train_model", counting)
    cfg = QUICK
    data = {k: v[:100] for k, v in data.items()}
    first = T.train_cached("sae+bnsae", **data, **cfg, seed=0, device="cpu", progress=False)
    second = T.train_cached("sae+bnsae", **data, **cfg, seed=0, device="cpu", progress=False)
    assert len(calls) == 1 and not first.from_cache and second.from_cache
    assert list((tmp_path / "data" / "cache" / "models").glob("*.pt"))
    assert torch.equal(first.model(data["x_test"]), second.model(data["x_test"]))
    assert first.history.equals(second.history) or np.allclose(
        first.history.loss, second.history.loss, equal_nan=True)
    assert second.history.stage.tolist() == first.history.stage.tolist()
    # a different seed or different data is a different entry
    T.train_cached("sae+bnsae", **data, **cfg, seed=1, device="cpu", progress=False)
    changed = dict(data, y_train=1 - data["y_train"])
    T.train_cached("sae+bnsae", **changed, **cfg, seed=0, device="cpu", progress=False)
    assert len(calls) == 3


def test_data_fingerprint_changes_with_content():
    a = torch.zeros(3, 4)
    b = a.clone()
    b[1, 2] = 1e-6
    assert T.data_fingerprint(a) == T.data_fingerprint(a.numpy().copy())
    assert T.data_fingerprint(a) != T.data_fingerprint(b)
    assert T.data_fingerprint(a, None) != T.data_fingerprint(a)


# --------------------------------------------------------------------------- softmax stage, layer 2 rescale, Adam batches
def _softmax_objective(W, b, h2, y, l2):
    """The softmax stage's objective (float64): sum cross-entropy + N l2 |W|^2."""
    logits = h2 @ W.t() + b
    return torch.nn.functional.cross_entropy(logits, y, reduction="sum") + len(y) * l2 * W.square().sum()


def _reference_optimum(h2, y, l2):
    """An independent solve: float64 L-BFGS from zero on the raw (unstandardised) h2, run long."""
    W = torch.zeros(2, h2.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([W, b], lr=1, max_iter=20000, max_eval=40000, history_size=100,
                            tolerance_grad=1e-12, tolerance_change=1e-15, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = _softmax_objective(W, b, h2, y, l2)
        loss.backward()
        return loss

    opt.step(closure)
    return float(_softmax_objective(W, b, h2, y, l2).detach())


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_softmax_stage_reaches_the_convex_optimum(data, optimizer):
    """Weak, hard-to-separate signal: the softmax optimum must be reached whatever the optimiser of the other
    stages (with Adam's epoch schedule the old stage stayed at chance on the CI set)."""
    x, mask, y = planted(300, d=700, seed=3, strength=0.05)
    tc = TrainConfig(optimizer=optimizer, pretrain_iters=3, adam_epochs=2, adam_softmax_epochs=2, finetune=False,
                     softmax_l2=1e-3)
    small = dict(sae=SAEConfig(hidden=10), bnsae=BNSAEConfig(hidden=8), plain_sae=PlainSAEConfig(hidden=8))
    res = T.train_model("sae+bnsae", x, mask, y, **small, train=tc, seed=0, device="cpu", progress=False)
    model = res.model
    with torch.no_grad():
        h2 = model.hidden(x)[1].double()
    W = model.classifier.weight.detach().double().requires_grad_(True)
    b = model.classifier.bias.detach().double().requires_grad_(True)
    f = _softmax_objective(W, b, h2, y, tc.softmax_l2)
    f.backward()
    ref = _reference_optimum(h2, y, tc.softmax_l2)
    # optimal value to 1e-5 relative, and (near-)stationary: per-sample gradient tiny
    assert f.item() == pytest.approx(ref, rel=1e-5, abs=1e-6)
    gmax = max(W.grad.abs().max().item(), b.grad.abs().max().item()) / len(y)
    assert gmax < 1e-4, gmax
    assert res.stats["softmax"]["max_grad_per_sample"] <= tc.softmax_tol * 10
    # the stage decreases the objective monotonically (L-BFGS with strong Wolfe)
    loss = res.history[res.history.stage == "softmax"].loss.to_numpy()
    assert (np.diff(loss) <= 1e-6 * np.abs(loss[:-1])).all()


def test_plain_layer2_rescaled_and_alive_after_pretraining(data):
    """Lenz's scaleAndBiasWeights on layer 2: pre-activation std 1.5 and mean activation 0.15 per unit."""
    tc = dataclasses.replace(QUICK["train"], pretrain_iters=15)
    cfg = dict(QUICK, train=tc)
    res = T.train_model("sae-reg", data["x_train"], data["mask_train"], data["y_train"], **cfg, seed=0,
                        device="cpu", progress=False)
    l2 = res.model.layer2
    with torch.no_grad():
        h1 = res.model.layer1(data["x_train"])
        pre = h1 @ l2.weight.T
        h2 = l2(h1)
    torch.testing.assert_close(pre.std(0), torch.full((pre.shape[1],), 1.5), rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(h2.mean(0), torch.full((pre.shape[1],), 0.15), rtol=1e-3, atol=1e-3)
    assert (h2 < 0.05).float().mean().item() < 0.5


def test_plain_layer2_dead_without_rescale_lenz_sparsity(data):
    """The motivation of the rescale: lambda = 3 sparsity alone drives layer 2 towards zero."""
    tc = dataclasses.replace(QUICK["train"], pretrain_iters=15)
    cfg = dict(QUICK, train=tc, plain_sae=PlainSAEConfig(hidden=12, rescale=False))
    res = T.train_model("sae-reg", data["x_train"], data["mask_train"], data["y_train"], **cfg, seed=0,
                        device="cpu", progress=False)
    with torch.no_grad():
        h2 = res.model.hidden(data["x_train"])[1]
    assert h2.mean().item() < 0.05


def test_adam_batch_size_keeps_min_batches_and_bn_never_sees_one_row():
    tc = TrainConfig(adam_batch=256, adam_min_batches=25)
    assert T.adam_batch_size(tc, 6326) == 256                 # Cornell: 25 batches of <= 256
    assert T.adam_batch_size(tc, 433) == 18                   # small set: still 25 batches an epoch
    assert T.adam_batch_size(dataclasses.replace(tc, adam_min_batches=1), 433) == 256
    # 433 rows in batches of <= 18: an even split never leaves a 1-row batch (BN would raise)
    x, mask, y = planted(433, d=70, seed=5)
    cfg = dict(sae=SAEConfig(hidden=6), bnsae=BNSAEConfig(hidden=5), plain_sae=PlainSAEConfig(hidden=5),
               train=TrainConfig(optimizer="adam", adam_epochs=1, adam_finetune_epochs=1))
    res = T.train_model("bnsae+bnsae", x, mask, y, **cfg, seed=0, device="cpu", progress=False)
    assert np.isfinite(res.history.loss).all()


@pytest.mark.parametrize("n", [3, 25, 49])
def test_adam_batches_never_have_one_row(n):
    """Tiny training sets (a root of a handful of images): BN needs two rows per batch."""
    from bnsae.training import _MiniBatchAdam
    seen = []
    w = torch.zeros(1, requires_grad=True)
    opt = _MiniBatchAdam([w], lambda idx: (seen.append(idx.numel()) or (w * idx.numel()).sum(), None), n,
                         batch=1, lr=0.1, generator=torch.Generator().manual_seed(0), device="cpu")
    opt.iteration()
    assert sum(seen) == n and min(seen) >= 2
