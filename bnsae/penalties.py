"""Regularisers of the layer-wise sparse autoencoders (docs/method.md s.4).

Lenz, Lee & Saxena (IJRR 2015), eq. for the layer-1 cost:

    1/2 sum mask (r - x)^2 + lambda sum_j sqrt(h_j^2 + 1e-5)
        + N [3e-4 sum_ji sqrt(W_ji^2 + 1e-7) + 0.01 L_W]

with the *multimodal group regularisation*

    m_jr = (1/s) log sum_{i in r} exp(s sqrt(W_ji^2 + 1e-7))  -  (1/s) log(n_r exp(s sqrt(1e-7)))
    L_W  = sum_{j, r} log(1 + beta m_jr^2)

``m_jr`` is a smooth maximum of |W_ji| over the inputs ``i`` of channel group
``r`` (D, Y, U, V, Nx, Ny, Nz), shifted so that an all-zero group gives 0;
``log(1 + beta m^2)`` is a smooth 0/1 indicator, so ``L_W`` is a smooth count
of how many channel groups each hidden unit uses. The smooth max is computed
with ``torch.logsumexp`` (stable for s = 200..300).

Groups are given either as an int ``G`` (``G`` equal contiguous blocks, the
feature layout of ``bnsae.features``) or as a ``(D,)`` long tensor of group
ids. Every function here is differentiable and works in float32 and float64.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

GROUP_EPS = 1e-7     # the sqrt(W^2 + 1e-7) smoothing inside m_jr (Lenz)


def smoothed_l1(v: Tensor, eps: float) -> Tensor:
    """Smoothed L1 norm ``sum sqrt(v^2 + eps)`` (a scalar)."""
    return torch.sqrt(v * v + eps).sum()


def activation_sparsity(h: Tensor, lam: float, eps: float = 1e-5) -> Tensor:
    """Lenz's L1 activation penalty ``lambda * sum sqrt(h^2 + eps)`` over a batch (N, H)."""
    return lam * smoothed_l1(h, eps)


def weight_l1(W: Tensor, coef: float, eps: float = 1e-7) -> Tensor:
    """Smoothed L1 weight penalty ``coef * sum sqrt(W^2 + eps)`` (caller multiplies coef by N)."""
    return coef * smoothed_l1(W, eps)


def _group_layout(groups, D: int, device) -> tuple[Tensor | None, list[int]]:
    """(column permutation or None if already contiguous, sizes of the groups in order)."""
    if isinstance(groups, int):
        if D % groups:
            raise ValueError(f"{D} inputs do not split into {groups} equal groups")
        return None, [D // groups] * groups
    g = torch.as_tensor(groups, device=device).long().view(-1)
    if g.numel() != D:
        raise ValueError(f"groups has {g.numel()} entries for {D} inputs")
    _, counts = torch.unique_consecutive(torch.sort(g).values, return_counts=True)
    contiguous = bool((g[1:] >= g[:-1]).all()) if D > 1 else True
    perm = None if contiguous else torch.argsort(g, stable=True)
    return perm, counts.tolist()


def group_max(W: Tensor, groups, s: float) -> Tensor:
    """``m_jr``: baseline-shifted smooth max of |W_ji| over each group, shape (H, G)."""
    H, D = W.shape
    perm, sizes = _group_layout(groups, D, W.device)
    a = s * torch.sqrt(W * W + GROUP_EPS)                               # (H, D)
    if perm is not None:
        a = a[:, perm]
    if len(set(sizes)) == 1:
        lse = torch.logsumexp(a.view(H, len(sizes), sizes[0]), dim=2)   # (H, G)
    else:
        lse = torch.stack([torch.logsumexp(part, dim=1) for part in torch.split(a, sizes, dim=1)], dim=1)
    n = torch.tensor(sizes, dtype=W.dtype, device=W.device)            # (G,)
    zero_row = torch.log(n) + s * math.sqrt(GROUP_EPS)                  # (G,) log(n_r exp(s sqrt(eps)))
    return (lse - zero_row) / s                                         # (H, G)


def group_sparsity_penalty(W: Tensor, groups, s: float, beta: float) -> Tensor:
    """Multimodal group regularisation ``L_W = sum_{j,r} log(1 + beta m_jr^2)`` (a scalar)."""
    m = group_max(W, groups, s)                                         # (H, G)
    return torch.log1p(beta * m * m).sum()


@torch.no_grad()
def groups_used(W: Tensor, groups, threshold: float = 0.25) -> Tensor:
    """How many channel groups each hidden unit uses, shape (H,) int64.

    A group counts as used by unit ``j`` when its largest |W_ji| is at least
    ``threshold`` times the unit's largest |W_ji| over all inputs (a relative,
    scale-free criterion: the weights of different layers and stages differ in
    scale). This is the hard count that ``L_W`` smooths.
    """
    H, D = W.shape
    perm, sizes = _group_layout(groups, D, W.device)
    a = W.abs()
    if perm is not None:
        a = a[:, perm]
    gmax = torch.stack([part.amax(dim=1) for part in torch.split(a, sizes, dim=1)], dim=1)  # (H, G)
    top = gmax.amax(dim=1, keepdim=True).clamp_min(torch.finfo(W.dtype).tiny)            # (H, 1)
    return (gmax >= threshold * top).sum(dim=1)


class _FusedWeightPenalty(torch.autograd.Function):
    """``l1 * sum sqrt(W^2 + eps) + g * L_W`` in one pass with an analytic gradient.

    For equal contiguous groups only. With ``a = sqrt(W^2 + 1e-7)``:
    d/dW sum a = W / a, and d m_jr / dW_ji = softmax_i(s a_j,r) W_ji / a_ji,
    d L_W / d m = 2 beta m / (1 + beta m^2).
    """

    @staticmethod
    def forward(ctx, W, l1, g, G, s, beta, eps):
        H, D = W.shape
        a = torch.sqrt(W * W + eps)                                  # (H, D)
        val = l1 * a.sum() if l1 else W.new_zeros(())
        coef = None
        if g:
            u = a.view(H, G, D // G) * s                             # (H, G, n)
            umax = u.amax(dim=2, keepdim=True)                       # (H, G, 1)
            e = torch.exp(u - umax)                                  # (H, G, n)
            S = e.sum(dim=2, keepdim=True)                           # (H, G, 1)
            zero_row = math.log(D // G) + s * math.sqrt(GROUP_EPS)
            m = (umax + torch.log(S) - zero_row) / s                 # (H, G, 1)
            val = val + g * torch.log1p(beta * m * m).sum()
            coef = e.mul_(g * 2 * beta * m / ((1 + beta * m * m) * S)).view(H, D)   # (H, D)
        ctx.save_for_backward(W, a, coef if coef is not None else W.new_zeros(0))
        ctx.l1, ctx.g = l1, g
        return val

    @staticmethod
    def backward(ctx, gv):
        W, a, coef = ctx.saved_tensors
        w_over_a = W / a                                             # (H, D)
        if ctx.g:
            grad = w_over_a * (coef + ctx.l1) if ctx.l1 else w_over_a * coef
        else:
            grad = w_over_a * ctx.l1
        return grad * gv, None, None, None, None, None, None


def weight_penalty(W: Tensor, l1: float, group: float = 0.0, groups=7, s: float = 200.0,
                   beta: float = 1e15, eps: float = 1e-7) -> Tensor:
    """``l1 * sum sqrt(W^2 + eps) + group * L_W(W; groups, s, beta)`` (fused when groups are equal blocks).

    Same value as ``weight_l1(W, l1, eps) + group * group_sparsity_penalty(W, groups, s, beta)``,
    about twice as fast and with fewer (H, D) temporaries (it runs at every
    L-BFGS evaluation of layer 1).
    """
    H, D = W.shape
    if group:
        perm, sizes = _group_layout(groups, D, W.device)
        if perm is not None or len(set(sizes)) != 1:
            return weight_l1(W, l1, eps) + group * group_sparsity_penalty(W, groups, s, beta)
        G = len(sizes)
    else:
        G = 1
    return _FusedWeightPenalty.apply(W, float(l1), float(group), G, float(s), float(beta), float(eps))
