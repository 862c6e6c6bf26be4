"""Layers of bnsae.models: eqs. (5)-(10), gradients, rescale, save/load."""
import numpy as np
import pytest
import torch
from torch.func import functional_call

from bnsae import models as M
from bnsae.config import BNSAEConfig, PlainSAEConfig, SAEConfig


pytestmark = pytest.mark.usefixtures("one_torch_thread")   # tiny tensors: see conftest


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def sigm(v):
    return 1.0 / (1.0 + np.exp(-v))


def make_bnsae(d=6, h=4, decoder="sigmoid"):
    layer = M.BNSAELayer(d, h, BNSAEConfig(hidden=h), decoder=decoder, generator=gen(0)).double()
    with torch.no_grad():
        layer.weight.copy_(torch.randn(h, d, generator=gen(1), dtype=torch.float64))
        layer.bias.copy_(torch.randn(h, generator=gen(2), dtype=torch.float64))
        layer.bn.weight.copy_(torch.tensor([0.5, 1.5, -1.0, 2.0], dtype=torch.float64)[:h])
        layer.bn.bias.copy_(torch.tensor([0.1, -0.2, 0.3, 0.0], dtype=torch.float64)[:h])
    return layer


def test_bnsae_forward_matches_numpy_train_mode():
    layer = make_bnsae().train()
    h1 = torch.rand(10, 6, generator=gen(3), dtype=torch.float64)
    out = layer(h1).detach().numpy()
    W, b = layer.weight.detach().numpy(), layer.bias.detach().numpy()
    g, be = layer.bn.weight.detach().numpy(), layer.bn.bias.detach().numpy()
    x = h1.numpy()
    a = x @ W.T + b                                  # W h1 + b
    mu = a.mean(axis=0)                              # eq. (5)
    var = ((a - mu) ** 2).mean(axis=0)               # eq. (6), biased
    a_hat = (a - mu) / np.sqrt(var + 1e-5)           # eq. (7)
    z = g * a_hat + be                               # eq. (8)
    mask = sigm(z)                                   # eq. (9)
    np.testing.assert_allclose(out, sigm(mask * a), rtol=1e-10)      # eq. (10)
    np.testing.assert_allclose(layer.bn_mask(h1).detach().numpy(), mask, rtol=1e-10)
    np.testing.assert_allclose(layer.preactivation(h1).detach().numpy(), a, rtol=1e-12)


def test_bnsae_forward_matches_numpy_eval_mode_and_differs_from_train():
    layer = make_bnsae()
    rm = torch.tensor([0.3, -0.1, 0.5, 1.0], dtype=torch.float64)
    rv = torch.tensor([2.0, 0.5, 1.0, 3.0], dtype=torch.float64)
    layer.bn.running_mean.copy_(rm)
    layer.bn.running_var.copy_(rv)
    layer.eval()
    h1 = torch.rand(7, 6, generator=gen(4), dtype=torch.float64)
    out = layer(h1).detach().numpy()
    a = h1.numpy() @ layer.weight.detach().numpy().T + layer.bias.detach().numpy()
    z = layer.bn.weight.detach().numpy() * (a - rm.numpy()) / np.sqrt(rv.numpy() + 1e-5) \
        + layer.bn.bias.detach().numpy()
    np.testing.assert_allclose(out, sigm(sigm(z) * a), rtol=1e-10)
    # eval output does not depend on the other rows; train output does
    np.testing.assert_allclose(layer(h1[:3]).detach().numpy(), out[:3], rtol=1e-12)
    layer.train()
    assert not np.allclose(layer(h1).detach().numpy(), out)
    assert not np.allclose(layer(h1[:3]).detach().numpy(), layer(h1).detach().numpy()[:3])


def test_mask_threshold():
    layer = make_bnsae().train()
    h1 = torch.rand(20, 6, generator=gen(5), dtype=torch.float64)
    base = layer(h1)
    torch.testing.assert_close(layer(h1, mask_threshold=0.0), base)
    torch.testing.assert_close(layer(h1, mask_threshold=None), base)
    Mk = layer.bn_mask(h1)
    tau = float(Mk.detach().median())
    cut = layer(h1, mask_threshold=tau)
    low = Mk < tau
    assert low.any()
    torch.testing.assert_close(cut[low], torch.full_like(cut[low], 0.5))      # sigm(0 * a)
    torch.testing.assert_close(cut[~low], base[~low])


class _Loss(torch.nn.Module):
    """Wraps a layer's ``pretrain_loss`` as forward so functional_call can substitute its parameters."""

    def __init__(self, m):
        super().__init__()
        self.m = m

    def forward(self, *args):
        return self.m.pretrain_loss(*args)


def _gradcheck_loss(layer, *args):
    wrapped = _Loss(layer)
    names = [f"m.{n}" for n, _ in layer.named_parameters()]
    params = tuple(p.detach().clone().requires_grad_() for p in layer.parameters())
    assert torch.autograd.gradcheck(lambda *ps: functional_call(wrapped, dict(zip(names, ps)), args), params)


def test_gradcheck_layer_losses():
    x = torch.randn(5, 14, generator=gen(6), dtype=torch.float64)
    mask = (torch.rand(5, 14, generator=gen(7)) > 0.3).double()
    h1 = torch.rand(5, 14, generator=gen(8), dtype=torch.float64)
    sae = M.SAELayer(14, 3, SAEConfig(hidden=3, group_s=5.0, group_beta=10.0), groups=7, generator=gen(9)).double()
    _gradcheck_loss(sae, x, mask)
    bn_lin = M.BNSAELayer(14, 3, BNSAEConfig(hidden=3), decoder="linear", generator=gen(10)).double().train()
    _gradcheck_loss(bn_lin, x, mask)
    bn_sig = M.BNSAELayer(14, 3, BNSAEConfig(hidden=3), decoder="sigmoid", generator=gen(11)).double().train()
    _gradcheck_loss(bn_sig, h1)
    plain = M.PlainSAELayer(14, 3, PlainSAEConfig(hidden=3), generator=gen(12)).double()
    _gradcheck_loss(plain, h1)


def test_workspace_gives_same_loss_and_gradient():
    x = torch.randn(6, 14, generator=gen(21), dtype=torch.float64)
    mask = (torch.rand(6, 14, generator=gen(22)) > 0.3).double()
    sae = M.SAELayer(14, 3, SAEConfig(hidden=3), generator=gen(23)).double()
    ref = sae.pretrain_loss(x, mask)
    g_ref, = torch.autograd.grad(ref, sae.weight)
    ws = {}
    for n in (6, 4):                       # second call reuses a view of the first buffers
        out = sae.pretrain_loss(x[:n], mask[:n], ws)
        g, = torch.autograd.grad(out, sae.weight)
    assert ws["bufs"][0].shape == (6, 14)
    ref4 = sae.pretrain_loss(x[:4], mask[:4])
    assert out.item() == pytest.approx(ref4.item(), rel=1e-12)
    torch.testing.assert_close(g, torch.autograd.grad(ref4, sae.weight)[0])
    assert not torch.allclose(g, g_ref)


def test_sae_reconstruction_loss_by_formula():
    x = torch.randn(4, 14, generator=gen(13), dtype=torch.float64)
    mask = (torch.rand(4, 14, generator=gen(14)) > 0.5).double()
    sae = M.SAELayer(14, 3, SAEConfig(hidden=3), generator=gen(15)).double()
    W = sae.weight.detach()
    r = torch.sigmoid(x @ W.T) @ W
    expect = 0.5 * (mask * (r - x) ** 2).sum()
    assert sae.reconstruction_loss(x, mask).item() == pytest.approx(expect.item(), rel=1e-12)
    assert sae.reconstruction_loss(x, mask, {}).item() == pytest.approx(expect.item(), rel=1e-12)
    # rows of the initial weight are unit-norm
    torch.testing.assert_close(W.norm(dim=1), torch.ones(3, dtype=torch.float64))


def test_rescale_targets():
    x = torch.randn(2000, 28, generator=gen(16)) + 0.5
    sae = M.SAELayer(28, 5, SAEConfig(hidden=5), generator=gen(17))
    sae.rescale_(x)
    pre = x @ sae.weight.detach().T
    torch.testing.assert_close(pre.std(dim=0), torch.full((5,), 1.5), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(sae(x).mean(dim=0), torch.full((5,), 0.15), rtol=1e-4, atol=1e-4)


def test_plain_layer2_rescale_targets_and_discards_pretrained_bias():
    h1 = torch.rand(3000, 12, generator=gen(21)) * 0.3
    layer = M.PlainSAELayer(12, 4, PlainSAEConfig(hidden=4), generator=gen(22))
    with torch.no_grad():
        layer.bias.fill_(-20.0)                        # a "dead" pretrained layer: every unit ~0
    assert layer(h1).max().item() < 1e-6
    direction = layer.weight.detach() / layer.weight.detach().norm(dim=1, keepdim=True)
    layer.rescale_(h1)
    pre = h1 @ layer.weight.detach().T
    torch.testing.assert_close(pre.std(dim=0), torch.full((4,), 1.5), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(layer(h1).mean(dim=0), torch.full((4,), 0.15), rtol=1e-4, atol=1e-4)
    # only the scale of each row changes, not its direction
    torch.testing.assert_close(layer.weight.detach() / layer.weight.detach().norm(dim=1, keepdim=True), direction)


@pytest.mark.parametrize("variant", M.VARIANTS)
def test_build_and_save_load_round_trip(variant, tmp_path):
    model = M.build_model(variant, in_features=28, hidden=(6, 5), generator=gen(18))
    kinds = {"sae-l1": (M.SAELayer, M.PlainSAELayer), "sae-reg": (M.SAELayer, M.PlainSAELayer),
             "sae+bnsae": (M.SAELayer, M.BNSAELayer), "bnsae+bnsae": (M.BNSAELayer, M.BNSAELayer)}[variant]
    assert isinstance(model.layer1, kinds[0]) and isinstance(model.layer2, kinds[1])
    x = torch.randn(9, 28, generator=gen(19))
    with torch.no_grad():                              # make the state non-trivial
        for p in model.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=gen(20)))
        model.train()(x)                              # updates BN running stats
    model.eval()
    path = tmp_path / "m.pt"
    M.save_model(model, path)
    back = M.load_model(path)
    assert back.variant == variant and not back.training
    assert torch.equal(model(x), back(x))
    assert torch.equal(model.predict_proba(x), back.predict_proba(x))
    h = back.hidden(x)
    assert [t.shape for t in h] == [(9, 6), (9, 5)]
    p = back.predict_proba(x)
    torch.testing.assert_close(p, torch.softmax(back(x), 1)[:, 1])
    assert torch.equal(back.predict(x), (p > 0.5).long())


def test_unknown_variant():
    with pytest.raises(ValueError):
        M.build_model("nope", 28)
