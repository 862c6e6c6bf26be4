"""Penalties of docs/method.md s.4 against hand computation and finite differences."""
import math

import pytest
import torch

from bnsae import penalties as P

W_ROWS = [[0.5, -0.2, 0.0, 1.0],
          [0.0, 0.0, -0.3, 0.1]]


pytestmark = pytest.mark.usefixtures("one_torch_thread")   # tiny tensors: see conftest


def hand_lw(rows, groups, s, beta):
    total = 0.0
    for row in rows:
        for g in sorted(set(groups)):
            vals = [row[i] for i, gi in enumerate(groups) if gi == g]
            lse = math.log(sum(math.exp(s * math.sqrt(v * v + 1e-7)) for v in vals))
            zero = math.log(len(vals) * math.exp(s * math.sqrt(1e-7)))
            m = (lse - zero) / s
            total += math.log(1 + beta * m * m)
    return total


def test_smoothed_l1_by_hand():
    v = torch.tensor([[0.5, -2.0], [0.0, 3.0]], dtype=torch.float64)
    expect = sum(math.sqrt(a * a + 1e-5) for a in (0.5, -2.0, 0.0, 3.0))
    assert P.smoothed_l1(v, 1e-5).item() == pytest.approx(expect, rel=1e-12)
    assert P.activation_sparsity(v, 3.0, 1e-5).item() == pytest.approx(3 * expect, rel=1e-12)
    assert P.weight_l1(v, 2.0, 1e-7).item() == pytest.approx(
        2 * sum(math.sqrt(a * a + 1e-7) for a in (0.5, -2.0, 0.0, 3.0)), rel=1e-12)


@pytest.mark.parametrize("s,beta", [(3.0, 2.0), (200.0, 1e15), (300.0, 5e4)])
def test_group_penalty_by_hand_two_groups(s, beta):
    W = torch.tensor(W_ROWS, dtype=torch.float64)
    expect = hand_lw(W_ROWS, [0, 0, 1, 1], s, beta)
    assert P.group_sparsity_penalty(W, 2, s, beta).item() == pytest.approx(expect, rel=1e-9)
    ids = torch.tensor([0, 0, 1, 1])
    assert P.group_sparsity_penalty(W, ids, s, beta).item() == pytest.approx(expect, rel=1e-9)


def test_group_penalty_noncontiguous_and_unequal_groups():
    W = torch.tensor(W_ROWS, dtype=torch.float64)
    groups = [1, 0, 1, 1]          # interleaved, sizes 1 and 3
    expect = hand_lw(W_ROWS, groups, 5.0, 10.0)
    assert P.group_sparsity_penalty(W, torch.tensor(groups), 5.0, 10.0).item() == pytest.approx(expect, rel=1e-9)


def test_zero_row_gives_zero_and_group_max_is_smooth_max():
    assert P.group_sparsity_penalty(torch.zeros(3, 8, dtype=torch.float64), 2, 200.0, 1e15).item() \
        == pytest.approx(0.0, abs=1e-6)
    W = torch.zeros(1, 8, dtype=torch.float64)
    W[0, 1] = 0.4
    m = P.group_max(W, 2, 300.0)
    assert m[0, 0].item() == pytest.approx(0.4, abs=0.02)    # smooth max of |W| over group 0
    assert m[0, 1].item() == pytest.approx(0.0, abs=1e-9)


def test_group_penalty_stable_in_float32_at_large_s():
    W = torch.randn(5, 4032) * 3.0       # s * |W| ~ 1e3: exp would overflow without logsumexp
    val = P.group_sparsity_penalty(W, 7, 300.0, 5e4)
    assert torch.isfinite(val)


def test_fused_weight_penalty_equals_reference():
    g = torch.Generator().manual_seed(0)
    W = (torch.randn(6, 28, generator=g, dtype=torch.float64) * 0.05).requires_grad_()
    ref = 0.3 * P.smoothed_l1(W, 1e-7) + 0.7 * P.group_sparsity_penalty(W, 7, 200.0, 1e15)
    fused = P.weight_penalty(W, 0.3, 0.7, 7, 200.0, 1e15)
    assert fused.item() == pytest.approx(ref.item(), rel=1e-12)
    g_ref, = torch.autograd.grad(ref, W)
    g_fus, = torch.autograd.grad(fused, W)
    torch.testing.assert_close(g_fus, g_ref)


def test_gradcheck_penalties():
    g = torch.Generator().manual_seed(1)
    W = (torch.randn(3, 8, generator=g, dtype=torch.float64) * 0.3).requires_grad_()
    assert torch.autograd.gradcheck(lambda w: P.smoothed_l1(w, 1e-5), (W,))
    assert torch.autograd.gradcheck(lambda w: P.activation_sparsity(w, 3.0), (W,))
    assert torch.autograd.gradcheck(lambda w: P.group_sparsity_penalty(w, 2, 5.0, 20.0), (W,))
    assert torch.autograd.gradcheck(lambda w: P.group_sparsity_penalty(w, torch.tensor([0, 1] * 4), 5.0, 20.0),
                                    (W,))
    assert torch.autograd.gradcheck(lambda w: P.weight_penalty(w, 0.5, 2.0, 2, 5.0, 20.0), (W,))
    assert torch.autograd.gradcheck(lambda w: P.weight_penalty(w, 0.5, 0.0), (W,))


def test_groups_used_counts_groups():
    W = torch.zeros(3, 8)
    W[0, 0] = 1.0                        # only group 0
    W[1, [0, 3, 5, 7]] = 1.0             # all four groups
    W[2, [2, 3]] = torch.tensor([1.0, 0.01])   # group 1 only (0.01 below the relative threshold)
    assert P.groups_used(W, 4, threshold=0.25).tolist() == [1, 4, 1]
