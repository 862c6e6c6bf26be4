"""Algorithm 1 (bnsae.training) on small constructed problems."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from bnsae import models as M
from bnsae import training as T
from bnsae.cache import CODE_VERSIONS
from bnsae.config import BNSAEConfig, PlainSAEConfig, SAEConfig, TrainConfig

SMALL = dict(sae=SAEConfig(hidden=16), bnsae=BNSAEConfig(hidden=12), plain_sae=PlainSAEConfig(hidden=12),
             train=TrainConfig(optimizer="lbfgs", pretrain_iters=8, finetune_epochs=1, iters_per_epoch=5))


def planted(n=400, d=4032, seed=0, strength=1.0):
    g = torch.Generator().manual_seed(seed)
    y = (torch.arange(n) % 2).long()[torch.randperm(n, generator=g)]
    direction = torch.randn(d, generator=g)
    direction /= direction.norm()
    mask = (torch.rand(n, d, generator=g) > 0.2).float()
    x = torch.randn(n, d, generator=g) * 0.5 + strength * 8.0 * (2.0 * y[:, None] - 1) * direction
    return x * mask, mask, y


pytestmark = pytest.mark.usefixtures("one_torch_thread")   # tiny tensors: see conftest


QUICK = dict(SMALL, train=TrainConfig(optimizer="lbfgs", pretrain_iters=3, iters_per_epoch=3, finetune=False))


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
    cfg = dict(SMALL, train=TrainConfig(optimizer="adam", adam_epochs=3, adam_finetune_epochs=2, adam_batch=100,
                                        adam_lr=3e-3))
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
    real = T.algorithm1

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(T, "algorithm1", counting)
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
    tc = TrainConfig(optimizer=optimizer, pretrain_iters=3, adam_epochs=2, finetune=False, softmax_l2=1e-3)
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


# --------------------------------------------------------------------------- Algorithm 1 as named stages
TINY = dict(sae=SAEConfig(hidden=8), bnsae=BNSAEConfig(hidden=6), plain_sae=PlainSAEConfig(hidden=6))


def _tiny_train(optimizer):
    return TrainConfig(optimizer=optimizer, pretrain_iters=4, finetune_epochs=1, iters_per_epoch=3, adam_epochs=2,
                       adam_finetune_epochs=2, adam_batch=20)


@pytest.fixture(scope="module")
def tiny():
    x, m, y = planted(120, d=140, seed=7, strength=0.3)
    return T.TrainData(x[:80], m[:80], y[:80], x[80:], y[80:])


# Recorded from the code before training was split into stages (one 155-line function with
# closures): sae+bnsae on ``tiny``, seed 0, CPU, one thread. Loss per history row (9 digits)
# and the sum of every floating state entry of the trained model.
RECORDED = {
    "lbfgs": ([3635.13721, 3588.48486, 3557.14893, 3495.69019, 22.1650314, 9.11981106, 8.9392395, 8.68413734,
               41.8360946, 32.7767542, 28.4752143, 25.6041644, 25.1237351, 24.7010901, 24.6872631, 24.6866787,
               24.6854349, 24.6853118, 24.6852555, 24.6852528, 24.6852525, 21.5798264, 16.4985065, 8.69349003],
              {"layer1.weight": 0.121960246, "layer1.bias": -18.3231918, "layer2.weight": -16.5778479,
               "layer2.bias": 0.88069246, "layer2.decoder_bias": -6.41595089, "layer2.bn.weight": 5.86540538,
               "layer2.bn.bias": -0.00871064747, "layer2.bn.running_mean": -1.62759687,
               "layer2.bn.running_var": 0.209570681, "classifier.weight": 0.00597381592,
               "classifier.bias": 0.00273990631}),
    "adam": ([3668.80424, 3631.77708, 52.8688495, 49.0266728, 48.4944865, 46.4695693, 45.3914328, 44.2561826,
              43.0634514, 42.8153946, 42.5631149, 42.5330143, 42.5256997, 42.5244917, 42.5243908, 42.5243835,
              42.5243821, 42.5243821, 42.5243821, 40.9541045, 39.6864703],
             {"layer1.weight": 3.03864081, "layer1.bias": -18.3201711, "layer2.weight": -1.39258622,
              "layer2.bias": 0.0111008137, "layer2.decoder_bias": -0.303987708, "layer2.bn.weight": 5.90631121,
              "layer2.bn.bias": -0.039473095, "layer2.bn.running_mean": -0.192231219,
              "layer2.bn.running_var": 0.15045609, "classifier.weight": -0.00568151474,
              "classifier.bias": 0.00826358795}),
}


@pytest.mark.parametrize("optimizer", ["lbfgs", "adam"])
def test_same_numbers_as_before_the_split_into_stages(tiny, optimizer):
    prof = T.with_configs(None, **TINY, train=_tiny_train(optimizer))
    res = T.algorithm1("sae+bnsae", tiny, prof, seed=0, device="cpu", progress=False)
    loss, sums = RECORDED[optimizer]
    # Recorded on one machine; another CPU's kernels round differently (session 24's machine: up to
    # 2.6e-5 relative in the L-BFGS losses, whose line search amplifies the last bits, and 1.5e-5
    # absolute in the classifier weights' sum, a sum of terms of both signs), so the check is to 2e-4
    # relative and 1e-4 absolute: a change to the algorithm moves these numbers by far more.
    assert res.history.loss.tolist() == pytest.approx(loss, rel=2e-4)
    got = {k: v.double().sum().item() for k, v in res.model.state_dict().items() if v.is_floating_point()}
    assert got == pytest.approx(sums, rel=2e-4, abs=1e-4)


@pytest.mark.parametrize("optimizer", ["lbfgs", "adam"])
def test_stages_run_by_hand_are_algorithm1(tiny, optimizer):
    """Algorithm 1's steps called one after another give algorithm1's history and weights exactly."""
    tc = _tiny_train(optimizer)
    ref = T.algorithm1("sae-reg", tiny, T.with_configs(None, **TINY, train=tc), seed=3, device="cpu",
                       progress=False)
    d = tiny.to("cpu")
    torch.manual_seed(3)
    gen = torch.Generator().manual_seed(3)
    model = M.build_model("sae-reg", d.x.shape[1], **TINY, generator=gen)
    logs = [T.pretrain_layer1(model.layer1, d.x, d.mask, tc, gen)]
    with torch.no_grad():
        h1 = model.layer1(d.x)
    logs.append(T.pretrain_layer2(model.layer2, h1, tc, gen))
    with torch.no_grad():
        h2, h2_test = model.layer2(h1), model.layer2(model.layer1(d.x_test))
    logs.append(T.fit_softmax(model.classifier, h2, d.y, tc, test=(h2_test, d.y_test)))
    logs.append(T.finetune(model, d, tc, gen, group_reg=True))
    model.eval()
    for k, v in ref.model.state_dict().items():
        assert torch.equal(v, model.state_dict()[k]), k
    rows = [r for log in logs for r in log.rows]
    assert [r[0] for r in rows] == ref.history.stage.tolist()
    np.testing.assert_array_equal(np.array([r[2:] for r in rows], dtype=float),
                                  ref.history[["loss", "train_acc", "test_acc", "val_acc"]].to_numpy())
    assert [log.rows[-1][1] for log in logs] == [log.stats["iters"] for log in logs]   # iteration within the stage
    assert ref.history.iteration.tolist() == list(range(1, len(rows) + 1))            # ... global in the history


def test_layer1_cache_resumes_exactly(tiny, tmp_path, monkeypatch):
    """Trained here, taken from the layer-1 cache, or not cached at all: the same history and weights."""
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))
    prof = T.with_configs(None, **TINY, train=_tiny_train("adam"))
    plain = T.algorithm1("sae+bnsae", tiny, prof, seed=0, device="cpu", progress=False)
    built = T.algorithm1("sae+bnsae", tiny, prof, seed=0, device="cpu", progress=False, layer1_cache=True)
    hit = T.algorithm1("sae+bnsae:gate", tiny, prof, seed=0, device="cpu", progress=False, layer1_cache=True)
    alone = T.algorithm1("sae+bnsae:gate", tiny, prof, seed=0, device="cpu", progress=False)
    assert len(list((tmp_path / "data" / "cache" / "layer1").glob("*.pt"))) == 1
    assert "from_cache" not in built.stats["pretrain1"] and hit.stats["pretrain1"]["from_cache"]
    for a, b in ((plain, built), (alone, hit)):
        assert a.history.equals(b.history)
        for k, v in a.model.state_dict().items():
            assert torch.equal(v, b.model.state_dict()[k]), k


def test_keyword_form_is_algorithm1(tiny):
    tc = _tiny_train("lbfgs")
    a = T.train_model("sae-l1", tiny.x, tiny.mask, tiny.y, tiny.x_test, tiny.y_test, **TINY, train=tc, seed=1,
                      device="cpu", progress=False)
    b = T.algorithm1("sae-l1", tiny, T.with_configs(None, **TINY, train=tc), seed=1, device="cpu", progress=False)
    assert a.history.equals(b.history) and a.config == b.config
    assert all(torch.equal(v, b.model.state_dict()[k]) for k, v in a.model.state_dict().items())


def test_cache_keys_hold_what_training_depends_on(tmp_path, monkeypatch):
    """The model and layer-1 keys (bnsae.cache.make_key, stage "train"): what each holds, and their
    names pinned, so that an accidental change of a key (every cached model retrained) fails here.
    Changed on purpose by issue 10 (one key helper; TrainConfig's two unused softmax fields gone)."""
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))
    g = torch.Generator().manual_seed(11)
    x = torch.randn(40, 70, generator=g)
    m = (torch.rand(40, 70, generator=g) > 0.2).float()
    y = torch.arange(40) % 2
    small = dict(sae=SAEConfig(hidden=4), bnsae=BNSAEConfig(hidden=3), plain_sae=PlainSAEConfig(hidden=3),
                 train=TrainConfig(optimizer="lbfgs", pretrain_iters=2, finetune=False, softmax_max_iters=5))
    T.train_cached("sae+bnsae:gate", x * m, m, y, x[:10], y[:10], **small, seed=2, device="cpu", progress=False,
                   key={"split": "k"})
    cache = tmp_path / "data" / "cache"
    models, layer1 = sorted((cache / "models").glob("*.pt")), sorted((cache / "layer1").glob("*.pt"))
    assert len(models) == 1 and len(layer1) == 1
    mk = json.loads(models[0].with_suffix(".key.json").read_text())
    assert set(mk) == {"variant", "seed", "sae", "bnsae", "plain_sae", "train", "data", "extra", "code"}
    assert mk["code"] == {"train": CODE_VERSIONS["train"]} and mk["extra"] == {"split": "k"}
    assert mk["variant"] == "sae+bnsae:gate" and mk["seed"] == 2 and mk["train"]["pretrain_iters"] == 2
    assert not {"softmax_epochs", "adam_softmax_epochs"} & set(mk["train"])
    lk = json.loads(layer1[0].with_suffix(".key.json").read_text())
    assert lk["code"] == {"train": CODE_VERSIONS["train"]} and lk["kind"] == "sae" and lk["hidden"] == [4, 3]
    assert [models[0].name, layer1[0].name] == ["921ff45f3299eb80.pt", "85875d1cae1909a0.pt"]


def test_train_data_fingerprint_is_the_model_key_data(tiny):
    assert tiny.fingerprint() == T.data_fingerprint(tiny.x, tiny.mask, tiny.y, tiny.x_test, tiny.y_test, None, None)
    t = tiny.to("cpu")
    assert t.x.dtype == torch.float32 and t.y.dtype == torch.long and t.x_val is None
