"""The evaluation network: SAE layer, BN-SAE layer, plain SAE layer, softmax.

References (docs/method.md s.4-s.6):

* :class:`SAELayer` - layer 1 of Lenz et al. (IJRR 2015): ``h = sigm(W x)``
  without input bias, tied *linear* decoder ``r = W^T h``, masked squared
  reconstruction error, penalties of :mod:`bnsae.penalties`.
* :class:`BNSAELayer` - Shao et al., eqs. (5)-(10) and Algorithm 1 steps 3-5:
  ``a = W h + b``; ``a_hat = (a - mu) / sqrt(var + eps)`` (eqs. 5-7);
  ``z = gamma a_hat + beta`` (eq. 8, with BN's beta named in the text);
  ``M = sigm(z)`` (eq. 9); ``h2 = sigm(M * a)`` (eq. 10).
  The paper leaves the mask's source and its use open; the layer takes a
  *reading* (:data:`READINGS`, named in a method as ``sae+bnsae:gate``):

  - ``literal`` - eqs. (9)-(10) as printed: ``M = sigm(BN(a))``,
    ``h2 = sigm(M * a)`` (eq. 10, ``F_masked = sigm(M_mask * WX)``). Plain
    ``sae+bnsae`` means this reading.
  - ``gate`` - ``M = sigm(BN(a))``, ``h2 = M * sigm(a)``: the mask multiplies
    the activation, following "the values of features filtered by the
    BN-based mask are mostly small" (Sec. III-A) and "the mask mechanism
    preserves high activation values and suppresses low ones" (Sec. IV-B).
  - ``input-mask`` - ``M = sigm(BN(h1))`` from the layer's *input*, as
    Algorithm 1 step 3 writes (``M_mask <- sigm(BN(h^1, gamma_0, beta_0))``),
    applied as eq. (10): ``h2 = sigm(M * a)``; needs as many inputs as
    units (200-200).
  - ``input-filter`` - ``M = sigm(BN(h1))`` filters the layer's input,
    ``h2 = sigm(W (M * h1) + b)``: "the features are filtered by a mask
    matrix generated with Batch Normalization" and "the output features of
    the first hidden layer are used as the input of the BN-SAE layer"
    (Sec. I, III-A), and "if the original input data is processed and
    filtered twice by the mask matrix" (Sec. III-B) - the mask acts on the
    data a layer receives.
* :class:`PlainSAELayer` - the baselines' layer 2: ``sigm(W h + b)``, tied
  sigmoid decoder, L1 activation sparsity.
* :class:`SoftmaxClassifier` - 2-class softmax (Algorithm 1 step 6); logit
  column 1 is "graspable" (y = 1), column 0 "not graspable".

Decisions where the sources leave a choice:

* Reconstruction loss of the layer-2 autoencoders (BN-SAE and plain SAE):
  squared error ``1/2 sum (sigm(W^T h2 + c) - h1)^2``, the objective of the
  paper's eq. (4) (cross-entropy would also suit h1 in (0, 1); eq. (4) is what
  the paper writes). The BN mask replaces the L1 activation penalty; the only
  extra term is the weight L1 ``3e-4 N sum sqrt(W^2 + 1e-7)``.
* A BN-SAE used as *layer 1* (the "two BN-SAE" ablation) reconstructs the
  real-valued whitened input, so its decoder is tied and linear, ``W^T h``,
  with the masked squared error of the SAE layer 1.
* :meth:`SAELayer.rescale_` (Lenz's post-pretraining rescale) multiplies each
  row of W so that the pre-activation ``W_j x`` has std 1.5 over the training
  set, then sets a per-unit offset ``b_j`` (solved by bisection) so that the
  mean activation ``mean_n sigm(W_j x_n + b_j)`` is 0.15. Lenz's network has
  no input bias during pretraining, but this offset acts as one afterwards:
  it is the layer's ``bias`` parameter (zero, and not optimised, during
  pretraining; trained jointly in fine-tuning).
* :meth:`PlainSAELayer.rescale_`: the same rescale for the baselines' plain
  layer 2 (Lenz's ``trainGraspMultiSparse.m`` calls ``scaleAndBiasWeights(W,
  feat, 1.5, 0.15)`` after pretraining *each* layer; the pretrained bias is
  discarded). Without it the lambda = 3 activation sparsity leaves layer 2
  dead after pretraining (all h2 ~ 0 on the CI set, measured by the lead).
  The BN-SAE layer is *not* rescaled: the paper describes no rescale, and its
  BN mask is what replaces the sparsity penalty.
* BatchNorm: ``nn.BatchNorm1d(affine=True)``: batch statistics in training,
  running statistics in evaluation. The trainer sets the running statistics
  to the full training set's statistics at the end of every stage.
"""
from __future__ import annotations

import io
import json
from dataclasses import asdict

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from . import config as _config
from .config import BNSAEConfig, PlainSAEConfig, SAEConfig
from .penalties import activation_sparsity, weight_l1, weight_penalty

VARIANTS = ("sae-l1", "sae-reg", "sae+bnsae", "bnsae+bnsae")
READINGS = ("literal", "gate", "input-mask", "input-filter")   # readings of eqs. (5)-(10), module doc
DEFAULT_READING = "literal"          # what a method name without ":reading" means
READING_FORMULAS = {                 # (mask, output) of each reading, for plots and tables
    "literal": ("M = sigm(BN(a))", "h2 = sigm(M * a)"),
    "gate": ("M = sigm(BN(a))", "h2 = M * sigm(a)"),
    "input-mask": ("M = sigm(BN(h1))", "h2 = sigm(M * a)"),
    "input-filter": ("M = sigm(BN(h1))", "h2 = sigm(W (M * h1) + b)"),
}

# variant -> (layer-1 kind, layer-1 uses L_W, layer-2 kind)
VARIANT_SPEC = {
    "sae-l1": ("sae", False, "sae"),          # Lenz's two-layer SAE with L1 sparsity only
    "sae-reg": ("sae", True, "sae"),          # Lenz's two-layer SAE with group regularisation
    "sae+bnsae": ("sae", True, "bnsae"),      # the paper's model
    "bnsae+bnsae": ("bnsae", False, "bnsae"),  # Table III ablation: both layers BN-SAE
}


def parse_method(name: str) -> tuple[str, str]:
    """``"sae+bnsae:gate"`` -> ``("sae+bnsae", "gate")``; no ``:reading`` means the literal one.

    A reading is allowed only on variants with BN-SAE layers; a bad name
    raises ``ValueError`` naming the choices.
    """
    base, sep, reading = str(name).partition(":")
    if base not in VARIANT_SPEC:
        raise ValueError(f"unknown variant {name!r}; choose from {VARIANTS} (BN-SAE variants take "
                         f"':reading', one of {READINGS})")
    if not sep:
        return base, DEFAULT_READING
    if VARIANT_SPEC[base][2] != "bnsae":
        raise ValueError(f"{name!r}: {base!r} has no BN-SAE layer to take a reading")
    if reading not in READINGS:
        raise ValueError(f"{name!r}: unknown reading {reading!r}; choose from {READINGS}")
    return base, reading


def canonical_method(name: str) -> str:
    """The one name of a variant: the literal reading drops its suffix (``sae+bnsae:literal`` -> ``sae+bnsae``)."""
    base, reading = parse_method(name)
    return base if reading == DEFAULT_READING else f"{base}:{reading}"


def is_variant(name: str) -> bool:
    """True for a network variant name, with or without a reading."""
    try:
        parse_method(name)
    except ValueError:
        return False
    return True


def method_names(readings=READINGS) -> tuple[str, ...]:
    """Every network method name: the base variants, then each BN-SAE variant per non-literal reading."""
    extra = [f"{b}:{r}" for b in VARIANTS if VARIANT_SPEC[b][2] == "bnsae" for r in readings
             if r != DEFAULT_READING]
    return VARIANTS + tuple(extra)


def layer_readings(name: str, in_features: int, hidden1: int) -> tuple[str | None, str | None]:
    """The reading of each layer of variant ``name`` (None for a non-BN-SAE layer).

    ``input-mask`` needs a layer with as many inputs as units; a BN-SAE
    layer 1 (4032 -> 200) cannot take it and keeps the literal reading there.
    """
    base, reading = parse_method(name)
    kind1, _, kind2 = VARIANT_SPEC[base]
    r1 = None
    if kind1 == "bnsae":
        r1 = DEFAULT_READING if reading == "input-mask" and in_features != hidden1 else reading
    return r1, (reading if kind2 == "bnsae" else None)


def _init_rows(out_features: int, in_features: int, std: float, generator) -> Tensor:
    """randn * std, each row L2-normalised (Lenz)."""
    W = torch.randn(out_features, in_features, generator=generator) * std
    return W / W.norm(dim=1, keepdim=True).clamp_min(1e-12)


# --------------------------------------------------------------------------- fused masked reconstruction
class _MaskedTiedDecoderLoss(torch.autograd.Function):
    """``1/2 sum mask (h W - x)^2`` with hand-written backward.

    Three (N, H, D) matmuls in all (forward ``h W``, backward ``G W^T`` and
    ``h^T G``), written into optional preallocated (N, D) workspaces: fresh
    100 MB tensors per evaluation cost more in page faults than the matmul.
    """

    @staticmethod
    def forward(ctx, h, W, x, mask, buf_e, buf_g):
        e = torch.mm(h, W, out=buf_e) if buf_e is not None else torch.mm(h, W)   # (N, D) r
        e.sub_(x)                                                                # (N, D) r - x
        g = torch.mul(e, mask, out=buf_g) if buf_g is not None else e * mask     # (N, D) mask (r - x)
        loss = 0.5 * torch.dot(g.view(-1), e.view(-1))
        ctx.save_for_backward(h, W, g)
        return loss

    @staticmethod
    def backward(ctx, gl):
        h, W, g = ctx.saved_tensors
        dh = torch.mm(g, W.t()).mul_(gl) if ctx.needs_input_grad[0] else None   # (N, H)
        dW = torch.mm(h.t(), g).mul_(gl) if ctx.needs_input_grad[1] else None   # (H, D)
        return dh, dW, None, None, None, None


def masked_tied_reconstruction(h: Tensor, W: Tensor, x: Tensor, mask: Tensor,
                               workspace: dict | None = None) -> Tensor:
    """``1/2 sum(mask * (W^T h - x)^2)`` for a batch: h (N, H), W (H, D), x and mask (N, D).

    ``workspace`` (a dict, filled on first use) holds two (N_max, D) buffers
    reused across calls; the result of one call must be backpropagated before
    the next call with the same workspace.
    """
    if workspace is None:
        return _MaskedTiedDecoderLoss.apply(h, W, x, mask, None, None)
    N, D = x.shape
    bufs = workspace.get("bufs")
    if bufs is None or bufs[0].shape[0] < N or bufs[0].shape[1] != D or bufs[0].dtype != x.dtype \
            or bufs[0].device != x.device:
        bufs = workspace["bufs"] = (torch.empty(N, D, dtype=x.dtype, device=x.device),
                                    torch.empty(N, D, dtype=x.dtype, device=x.device))
    return _MaskedTiedDecoderLoss.apply(h, W, x, mask, bufs[0][:N], bufs[1][:N])


@torch.no_grad()
def rescale_sigmoid_units_(weight: Tensor, bias: Tensor, inp: Tensor, target_std: float, target_mean: float,
                           batch: int = 8192) -> None:
    """Lenz's ``scaleAndBiasWeights(W, data, 1.5, 0.15)`` for units ``sigm(W inp + b)``, in place.

    Each row of ``weight (H, D)`` is scaled so that the pre-activation
    ``W_j inp`` (without bias) has std ``target_std`` over ``inp (N, D)``; then
    ``bias (H,)`` is set (bisection: the mean activation is increasing in
    ``b_j``) so that ``mean_n sigm(W_j inp_n + b_j) = target_mean``. A pretrained
    bias is discarded, as in Lenz's code.
    """
    pre = torch.cat([inp[i:i + batch] @ weight.t() for i in range(0, inp.shape[0], batch)])  # (N, H)
    scale = target_std / pre.std(dim=0).clamp_min(1e-12)                                       # (H,)
    weight.mul_(scale[:, None])
    pre.mul_(scale)
    lo = torch.full_like(scale, -30.0)
    hi = torch.full_like(scale, 30.0)
    for _ in range(50):                       # bisection: mean sigm(pre + b) is increasing in b
        mid = 0.5 * (lo + hi)
        above = torch.sigmoid(pre + mid).mean(dim=0) > target_mean
        hi = torch.where(above, mid, hi)
        lo = torch.where(above, lo, mid)
    bias.copy_(0.5 * (lo + hi))


# --------------------------------------------------------------------------- layers
class SAELayer(nn.Module):
    """Layer 1 (Lenz): ``h = sigm(W x + b)``, b = 0 until :meth:`rescale_`; tied linear decoder."""

    kind = "sae"

    def __init__(self, in_features: int, hidden: int, cfg: SAEConfig = SAEConfig(),
                 groups=7, group_reg: bool = True, generator=None):
        super().__init__()
        self.cfg = cfg
        self.group_reg = group_reg
        self.weight = nn.Parameter(_init_rows(hidden, in_features, cfg.init_std, generator))  # (H, D)
        self.bias = nn.Parameter(torch.zeros(hidden))                                          # (H,)
        g = torch.arange(in_features) // (in_features // groups) if isinstance(groups, int) \
            else torch.as_tensor(groups).long()
        self.register_buffer("groups", g)                                                      # (D,)
        self.n_groups = int(g.max()) + 1

    def forward(self, x: Tensor) -> Tensor:
        return torch.sigmoid(F.linear(x, self.weight, self.bias))   # (N, H)

    def reconstruct(self, h: Tensor) -> Tensor:
        return h @ self.weight                                       # (N, D)

    def reconstruction_loss(self, x: Tensor, mask: Tensor, workspace: dict | None = None) -> Tensor:
        """``1/2 sum(mask * (r - x)^2)`` with ``r = W^T sigm(W x + b)``."""
        return masked_tied_reconstruction(self(x), self.weight, x, mask, workspace)

    def pretrain_loss(self, x: Tensor, mask: Tensor, workspace: dict | None = None) -> Tensor:
        """Lenz's layer-1 cost; weight terms scaled by the batch size N."""
        c, N = self.cfg, x.shape[0]
        h = self(x)                                                                  # (N, H)
        loss = masked_tied_reconstruction(h, self.weight, x, mask, workspace)
        loss = loss + activation_sparsity(h, c.sparsity_lambda, c.sparsity_eps)
        group = N * c.group_weight if self.group_reg else 0.0
        return loss + weight_penalty(self.weight, N * c.weight_l1, group, self.groups, c.group_s, c.group_beta,
                                     c.weight_eps)

    @torch.no_grad()
    def rescale_(self, x: Tensor, batch: int = 8192) -> "SAELayer":
        """Lenz's rescale: pre-activation std 1.5 and mean activation 0.15 per unit (see module doc)."""
        rescale_sigmoid_units_(self.weight, self.bias, x, self.cfg.target_preact_std,
                               self.cfg.target_mean_activation, batch)
        return self


class BNSAELayer(nn.Module):
    """BN-masked SAE layer, eqs. (5)-(10), in one of :data:`READINGS` (module doc).

    ``literal`` (default): ``h2 = sigm(sigm(BN(a)) * a)``, ``a = W h1 + b``.
    """

    kind = "bnsae"

    def __init__(self, in_features: int, hidden: int, cfg: BNSAEConfig = BNSAEConfig(),
                 decoder: str = "sigmoid", init_std: float = 0.01, generator=None, reading: str = DEFAULT_READING):
        super().__init__()
        if decoder not in ("sigmoid", "linear"):
            raise ValueError(f"decoder must be 'sigmoid' or 'linear', not {decoder!r}")
        if reading not in READINGS:
            raise ValueError(f"unknown reading {reading!r}; choose from {READINGS}")
        if reading == "input-mask" and in_features != hidden:
            raise ValueError(f"reading 'input-mask' multiplies the {hidden} units by a mask of the "
                             f"{in_features} inputs: it needs as many inputs as units")
        self.cfg = cfg
        self.decoder = decoder
        self.reading = reading
        self.masks_input = reading in ("input-mask", "input-filter")   # M from h1 (Algorithm 1 step 3)
        self.weight = nn.Parameter(_init_rows(hidden, in_features, init_std, generator))  # (H, D)
        self.bias = nn.Parameter(torch.zeros(hidden))                                      # (H,)
        n_bn = in_features if self.masks_input else hidden
        self.bn = nn.BatchNorm1d(n_bn, eps=cfg.bn_eps, momentum=cfg.bn_momentum, affine=True)
        with torch.no_grad():
            self.bn.weight.fill_(cfg.gamma_init)    # gamma
            self.bn.bias.fill_(cfg.beta_init)       # beta
        self.decoder_bias = nn.Parameter(torch.zeros(in_features)) if decoder == "sigmoid" else None

    def preactivation(self, h1: Tensor) -> Tensor:
        return F.linear(h1, self.weight, self.bias)                 # (N, H) a = W h1 + b

    def bn_mask(self, h1: Tensor, mask_threshold: float | None = None) -> Tensor:
        """The mask M = sigm(gamma BN(.) + beta), eqs. (5)-(9), of ``a`` or (input readings) of ``h1``.

        ``mask_threshold``: entries below it set to 0 (the explorer's tau).
        """
        src = h1 if self.masks_input else self.preactivation(h1)
        M = torch.sigmoid(self.bn(src))                             # (N, H) or (N, D) eq. (9)
        if mask_threshold:
            M = M * (M >= mask_threshold)
        return M

    def apply_mask(self, h1: Tensor, M: Tensor) -> Tensor:
        """The layer output from its input and mask, eq. (10) in this reading."""
        if self.reading == "input-filter":
            return torch.sigmoid(self.preactivation(M * h1))        # (N, H) sigm(W (M * h1) + b)
        a = self.preactivation(h1)                                  # (N, H)
        if self.reading == "gate":
            return M * torch.sigmoid(a)                             # (N, H) M * sigm(a)
        return torch.sigmoid(M * a)                                 # (N, H) eq. (10)

    def forward(self, h1: Tensor, mask_threshold: float | None = None) -> Tensor:
        return self.apply_mask(h1, self.bn_mask(h1, mask_threshold))

    @torch.no_grad()
    def panels(self, h1: Tensor, mask_threshold: float | None = None) -> dict:
        """Fig. 3's quantities: features before the mask, the mask, the masked features, the output.

        ``pre_mask`` is what the mask multiplies: ``a`` (literal, input-mask),
        ``sigm(a)`` (gate) or ``h1`` (input-filter); ``masked = M * pre_mask``.
        """
        M = self.bn_mask(h1, mask_threshold)
        a = self.preactivation(h1)
        pre = {"gate": torch.sigmoid(a), "input-filter": h1}.get(self.reading, a)
        return {"pre_mask": pre, "mask": M, "masked": M * pre, "output": self.apply_mask(h1, M)}

    def reconstruct(self, h2: Tensor) -> Tensor:
        if self.decoder == "linear":
            return h2 @ self.weight                                 # (N, D)
        return torch.sigmoid(F.linear(h2, self.weight.t(), self.decoder_bias))   # (N, D)

    def reconstruction_loss(self, inp: Tensor, mask: Tensor | None = None,
                            workspace: dict | None = None) -> Tensor:
        """Squared error 1/2 sum (r - inp)^2 (masked for the linear decoder on raw features)."""
        h2 = self(inp)
        if self.decoder == "linear":
            m = mask if mask is not None else torch.ones_like(inp)
            return masked_tied_reconstruction(h2, self.weight, inp, m, workspace)
        return 0.5 * (self.reconstruct(h2) - inp).square().sum()

    def pretrain_loss(self, inp: Tensor, mask: Tensor | None = None, workspace: dict | None = None) -> Tensor:
        """Reconstruction + ``N * 3e-4 * sum sqrt(W^2 + 1e-7)``; the BN mask replaces the L1 term."""
        N = inp.shape[0]
        return self.reconstruction_loss(inp, mask, workspace) + weight_l1(self.weight, N * self.cfg.weight_l1)


class PlainSAELayer(nn.Module):
    """Baseline layer 2: ``h2 = sigm(W h1 + b)``, tied sigmoid decoder, L1 activation sparsity."""

    kind = "sae"

    def __init__(self, in_features: int, hidden: int, cfg: PlainSAEConfig = PlainSAEConfig(),
                 init_std: float = 0.01, generator=None):
        super().__init__()
        self.cfg = cfg
        self.weight = nn.Parameter(_init_rows(hidden, in_features, init_std, generator))  # (H, D)
        self.bias = nn.Parameter(torch.zeros(hidden))                                      # (H,)
        self.decoder_bias = nn.Parameter(torch.zeros(in_features))                         # (D,)

    def forward(self, h1: Tensor, mask_threshold: float | None = None) -> Tensor:
        return torch.sigmoid(F.linear(h1, self.weight, self.bias))   # (N, H); no mask to threshold

    def reconstruct(self, h2: Tensor) -> Tensor:
        return torch.sigmoid(F.linear(h2, self.weight.t(), self.decoder_bias))   # (N, D)

    def reconstruction_loss(self, h1: Tensor, mask: Tensor | None = None, workspace=None) -> Tensor:
        return 0.5 * (self.reconstruct(self(h1)) - h1).square().sum()

    def pretrain_loss(self, h1: Tensor, mask: Tensor | None = None, workspace=None) -> Tensor:
        c, N = self.cfg, h1.shape[0]
        h2 = self(h1)                                                # (N, H)
        loss = 0.5 * (self.reconstruct(h2) - h1).square().sum()
        loss = loss + activation_sparsity(h2, c.sparsity_lambda, c.sparsity_eps)
        return loss + weight_l1(self.weight, N * c.weight_l1)

    @torch.no_grad()
    def rescale_(self, h1: Tensor, batch: int = 8192) -> "PlainSAELayer":
        """Lenz's post-pretraining rescale of layer 2 (``trainGraspMultiSparse.m`` applies
        ``scaleAndBiasWeights(.., 1.5, 0.15)`` to both layers): see :func:`rescale_sigmoid_units_`."""
        rescale_sigmoid_units_(self.weight, self.bias, h1, self.cfg.target_preact_std,
                               self.cfg.target_mean_activation, batch)
        return self


class SoftmaxClassifier(nn.Module):
    """2-class softmax on h2 (eq. 12). Logit column 1 = graspable (y = 1), column 0 = not."""

    GRASPABLE = 1

    def __init__(self, in_features: int, generator=None):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(2, in_features, generator=generator) * 0.01)   # (2, H)
        self.bias = nn.Parameter(torch.zeros(2))

    def forward(self, h2: Tensor) -> Tensor:
        return F.linear(h2, self.weight, self.bias)                  # (N, 2) logits


def _margin(z: Tensor) -> Tensor:
    """The logit margin ``z1 - z0`` (float64) of logits ``(N, 2)``."""
    z = z.double()
    return z[:, SoftmaxClassifier.GRASPABLE] - z[:, 1 - SoftmaxClassifier.GRASPABLE]


class EvaluationModel(nn.Module):
    """Grasp-rectangle scorer: layer 1, layer 2, softmax (Fig. 4)."""

    def __init__(self, layer1: nn.Module, layer2: nn.Module, classifier: SoftmaxClassifier,
                 variant: str = "", meta: dict | None = None):
        super().__init__()
        self.layer1, self.layer2, self.classifier = layer1, layer2, classifier
        self.variant = variant
        self.meta = meta or {}

    def _h1(self, x: Tensor, mask_threshold: float | None) -> Tensor:
        if isinstance(self.layer1, BNSAELayer):
            return self.layer1(x, mask_threshold)
        return self.layer1(x)

    def hidden(self, x: Tensor, mask_threshold: float | None = None) -> list[Tensor]:
        """Per-layer activations ``[h1 (N, H1), h2 (N, H2)]``."""
        h1 = self._h1(x, mask_threshold)                             # (N, H1)
        h2 = self.layer2(h1, mask_threshold)                         # (N, H2)
        return [h1, h2]

    def forward(self, x: Tensor, mask_threshold: float | None = None) -> Tensor:
        return self.classifier(self.hidden(x, mask_threshold)[1])    # (N, 2)

    @torch.no_grad()
    def predict_proba(self, x: Tensor, mask_threshold: float | None = None, batch: int = 8192) -> Tensor:
        """P(graspable) = softmax(logits)[:, 1], shape (N,)."""
        out = [torch.softmax(self(x[i:i + batch], mask_threshold), dim=1)[:, SoftmaxClassifier.GRASPABLE]
               for i in range(0, x.shape[0], batch)]
        return torch.cat(out) if out else x.new_zeros(0)

    @torch.no_grad()
    def decision_function(self, x: Tensor, mask_threshold: float | None = None, batch: int = 8192) -> Tensor:
        """Logit margin ``z1 - z0`` (N,) float64: the log-odds of graspable, ``P = sigm(margin)``.

        Unlike :meth:`predict_proba` it does not saturate: two rectangles whose float32
        probabilities both round to 1.0 still have different margins, so the search
        ranks on this (eq. 3's argmax is the same, since sigm is monotone).
        """
        out = [_margin(self(x[i:i + batch], mask_threshold)) for i in range(0, x.shape[0], batch)]
        return torch.cat(out) if out else x.new_zeros(0, dtype=torch.float64)

    @torch.no_grad()
    def block_decision_function(self, x: Tensor, cols: Tensor, n_inputs: int) -> Tensor:
        """:meth:`decision_function` of ``n_inputs``-wide inputs that are zero outside the columns
        ``cols``, given as those columns only (N, len(cols)), e.g. a search window's crop block. A
        first layer ``sigm(W x + b)`` (:class:`SAELayer`, eq. 1) multiplies only ``W[:, cols]``: the
        zero columns add nothing, so the margins are the dense ones up to float32 rounding. Any
        other first layer gets the dense input back."""
        cols = torch.as_tensor(cols, device=x.device)
        if type(self.layer1) is SAELayer:
            h1 = torch.sigmoid(F.linear(x, self.layer1.weight.index_select(1, cols), self.layer1.bias))
            return _margin(self.classifier(self.layer2(h1)))
        dense = x.new_zeros((x.shape[0], n_inputs))
        dense[:, cols] = x
        return self.decision_function(dense)

    @torch.no_grad()
    def predict(self, x: Tensor, mask_threshold: float | None = None) -> Tensor:
        """Class labels (N,) int64: 1 = graspable."""
        return (self.predict_proba(x, mask_threshold) > 0.5).long()


# --------------------------------------------------------------------------- variants
def build_model(variant: str, in_features: int = 4032, hidden=None, prof=None,
                sae: SAEConfig | None = None, bnsae: BNSAEConfig | None = None,
                plain_sae: PlainSAEConfig | None = None, groups=7, generator=None) -> EvaluationModel:
    """The named variant (see :data:`VARIANTS`, with an optional ``:reading``), freshly initialised.

    ``hidden=(H1, H2)``; by default layer 1 takes ``sae.hidden`` and layer 2
    the ``hidden`` of its own config (200-200 in the paper profile).
    Explicit configs override those of ``prof`` (default: the active profile).
    """
    variant = canonical_method(variant)
    base, _ = parse_method(variant)
    prof = prof or _config.profile()
    sae = sae or prof.sae
    bnsae = bnsae or prof.bnsae
    plain_sae = plain_sae or prof.plain_sae
    kind1, reg1, kind2 = VARIANT_SPEC[base]
    cfg2 = bnsae if kind2 == "bnsae" else plain_sae
    h1, h2 = hidden if hidden is not None else (sae.hidden, cfg2.hidden)
    r1, r2 = layer_readings(variant, in_features, h1)
    if kind1 == "sae":
        layer1 = SAELayer(in_features, h1, sae, groups=groups, group_reg=reg1, generator=generator)
    else:
        layer1 = BNSAELayer(in_features, h1, bnsae, decoder="linear", init_std=sae.init_std, generator=generator,
                            reading=r1)
    if kind2 == "bnsae":
        layer2 = BNSAELayer(h1, h2, bnsae, decoder="sigmoid", init_std=sae.init_std, generator=generator,
                            reading=r2)
    else:
        layer2 = PlainSAELayer(h1, h2, plain_sae, init_std=sae.init_std, generator=generator)
    meta = {"variant": variant, "in_features": in_features, "hidden": [h1, h2],
            "sae": asdict(sae), "bnsae": asdict(bnsae), "plain_sae": asdict(plain_sae)}
    return EvaluationModel(layer1, layer2, SoftmaxClassifier(h2, generator=generator), variant, meta)


def _config_from(cls, d: dict):
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def model_payload(model: EvaluationModel) -> dict:
    """What :func:`save_model` writes: ``{"config": json str, "state_dict": {...}}`` (tensors on CPU)."""
    return {"config": json.dumps(model.meta, sort_keys=True),
            "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}}


def model_from_payload(payload: dict) -> EvaluationModel:
    meta = json.loads(payload["config"])
    groups = payload["state_dict"].get("layer1.groups")
    model = build_model(meta["variant"], meta["in_features"], tuple(meta["hidden"]),
                        sae=_config_from(SAEConfig, meta["sae"]), bnsae=_config_from(BNSAEConfig, meta["bnsae"]),
                        plain_sae=_config_from(PlainSAEConfig, meta["plain_sae"]),
                        groups=groups if groups is not None else 7)
    model.load_state_dict(payload["state_dict"])
    return model.eval()


def save_model(model: EvaluationModel, path) -> None:
    """State dict and JSON config in one ``torch.save`` file (loadable with ``weights_only=True``)."""
    with open(path, "wb") as fh:
        torch.save(model_payload(model), fh)


def load_model(path, map_location="cpu") -> EvaluationModel:
    """Inverse of :func:`save_model`; the model comes back in eval mode."""
    with open(path, "rb") as fh:
        payload = torch.load(io.BytesIO(fh.read()), map_location=map_location, weights_only=True)
    return model_from_payload(payload)
