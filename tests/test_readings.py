"""Readings of eqs. (5)-(10): names, hand-computed forward passes, the shared layer-1 cache."""
import math

import numpy as np
import pytest
import torch

from bnsae import models as M
from bnsae import training as T
from bnsae.config import BNSAEConfig, PlainSAEConfig, SAEConfig, TrainConfig


def sigm(v):
    return 1.0 / (1.0 + math.exp(-v))


def tiny_layer(reading):
    """W = [[1, 0], [0, 2]], b = [0, -1]; BN in eval mode with mean 0, var 1, eps 0, gamma 1, beta 0."""
    layer = M.BNSAELayer(2, 2, BNSAEConfig(hidden=2, bn_eps=0.0), reading=reading)
    with torch.no_grad():
        layer.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 2.0]]))
        layer.bias.copy_(torch.tensor([0.0, -1.0]))
    return layer.eval()


H1 = torch.tensor([[1.0, 0.5]])          # a = W h1 + b = [1, 0]

EXPECTED = {
    # M = sigm(BN(a)) = [sigm(1), 1/2]; h2 = sigm(M * a)
    "literal": [sigm(sigm(1.0)), 0.5],
    # h2 = M * sigm(a) = [sigm(1)^2, 1/4]
    "gate": [sigm(1.0) ** 2, 0.25],
    # M = sigm(BN(h1)) = [sigm(1), sigm(0.5)]; h2 = sigm(M * a)
    "input-mask": [sigm(sigm(1.0)), 0.5],
    # M * h1 = [sigm(1), 0.5 sigm(0.5)]; h2 = sigm(W (M * h1) + b)
    "input-filter": [sigm(sigm(1.0)), sigm(2 * 0.5 * sigm(0.5) - 1.0)],
}


@pytest.mark.parametrize("reading", M.READINGS)
def test_forward_by_hand(reading):
    layer = tiny_layer(reading)
    np.testing.assert_allclose(layer(H1).detach().numpy()[0], EXPECTED[reading], rtol=1e-6)
    p = layer.panels(H1)
    np.testing.assert_allclose(p["output"].numpy()[0], EXPECTED[reading], rtol=1e-6)
    np.testing.assert_allclose(p["masked"].numpy(), (p["mask"] * p["pre_mask"]).numpy(), rtol=1e-6)


def test_mask_source_per_reading():
    assert tiny_layer("literal").bn_mask(H1).detach().numpy()[0] == pytest.approx([sigm(1.0), 0.5])
    assert tiny_layer("input-mask").bn_mask(H1).detach().numpy()[0] == pytest.approx([sigm(1.0), sigm(0.5)])
    # a threshold above every mask entry zeroes it: literal -> sigm(0) = 0.5, gate -> 0
    assert tiny_layer("literal")(H1, mask_threshold=0.99).detach().numpy()[0] == pytest.approx([0.5, 0.5])
    assert tiny_layer("gate")(H1, mask_threshold=0.99).detach().numpy()[0] == pytest.approx([0.0, 0.0])


def test_method_names():
    assert M.parse_method("sae+bnsae") == ("sae+bnsae", "literal")
    assert M.parse_method("bnsae+bnsae:gate") == ("bnsae+bnsae", "gate")
    assert M.canonical_method("sae+bnsae:literal") == "sae+bnsae"
    assert "sae+bnsae:input-mask" in M.method_names() and "sae-reg:gate" not in M.method_names()
    with pytest.raises(ValueError, match="unknown reading 'bogus'"):
        M.parse_method("sae+bnsae:bogus")
    with pytest.raises(ValueError, match="no BN-SAE layer"):
        M.parse_method("sae-reg:gate")
    assert not M.is_variant("shape") and M.is_variant("sae+bnsae:gate")


def test_build_model_readings():
    m = M.build_model("bnsae+bnsae:input-mask", in_features=30, hidden=(8, 8))
    assert m.layer1.reading == "literal" and m.layer2.reading == "input-mask"   # 30 inputs cannot mask 8 units
    assert m.variant == "bnsae+bnsae:input-mask"
    assert M.build_model("sae+bnsae:literal", in_features=30, hidden=(8, 8)).variant == "sae+bnsae"
    with pytest.raises(ValueError, match="as many inputs as units"):
        M.BNSAELayer(5, 3, reading="input-mask")
    back = M.model_from_payload(M.model_payload(M.build_model("sae+bnsae:input-filter", 30, (8, 8))))
    assert back.layer2.reading == "input-filter" and back.layer2.bn.num_features == 8


QUICK = dict(sae=SAEConfig(hidden=10), bnsae=BNSAEConfig(hidden=10), plain_sae=PlainSAEConfig(hidden=10),
             train=TrainConfig(adam_epochs=2, adam_finetune_epochs=1), device="cpu", progress=False)


@pytest.mark.usefixtures("one_torch_thread")
def test_layer1_trained_once_and_shared(tmp_path, monkeypatch):
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))
    rng = np.random.default_rng(0)
    x = rng.standard_normal((120, 40)).astype("float32")
    mask = np.ones_like(x)
    y = (x[:, 0] > 0).astype(int)
    alone = T.train_model("sae+bnsae:gate", x, mask, y, **QUICK, seed=0)
    first = T.train_cached("sae-reg", x, mask, y, **QUICK, seed=0)
    shared = T.train_cached("sae+bnsae:gate", x, mask, y, **QUICK, seed=0)
    assert "from_cache" not in first.stats["pretrain1"] and shared.stats["pretrain1"]["from_cache"]
    assert len(list((tmp_path / "data" / "cache" / "layer1").glob("*.pt"))) == 1
    for k, v in alone.model.state_dict().items():          # resuming from the cache changes nothing
        assert torch.equal(v, shared.model.state_dict()[k]), k
    assert shared.seconds >= shared.stats["pretrain1"]["seconds"]   # layer 1's time is counted
    T.train_cached("bnsae+bnsae:gate", x, mask, y, **QUICK, seed=0)   # another layer 1: its own entry
    assert len(list((tmp_path / "data" / "cache" / "layer1").glob("*.pt"))) == 2
