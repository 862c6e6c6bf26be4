"""The BN mask at work: Fig. 3 panels, Fig. 7 sparsity, the mask-threshold explorer.

* Fig. 3 (Shao et al. Sec. III-A): for a test case, the layer-2 features
  before the mask (the pre-activation ``a = W2 h1 + b2``, the paper's ``WX``),
  the mask ``M = sigm(BN(a))`` (eq. 9), the masked features ``M * a`` and the
  layer output ``sigm(M * a)`` (eq. 10) - in the literal reading; every
  reading of :data:`bnsae.models.READINGS` gives its own four panels
  (:meth:`bnsae.models.BNSAELayer.panels`).
* Fig. 7 (Sec. IV-B): the distribution of layer-2 activations over 100 test
  cases x all units, plain SAE layer (``sae-reg``) against BN-SAE layer
  (``sae+bnsae``), with two sparsity figures per layer: the share of
  activations below a small threshold, and the mean activation.
* The mask-threshold explorer: entries of ``M`` below ``tau`` set to 0 before
  eq. 10 (``EvaluationModel(..., mask_threshold=tau)``); readouts are the share
  of active (unzeroed) mask entries and the test accuracy; ``tau = 0`` is the
  unthresholded model.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import torch

from ..models import BNSAELayer, EvaluationModel


def _t(x) -> torch.Tensor:
    return x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x), dtype=torch.float32)


def _bn_layer(model: EvaluationModel) -> BNSAELayer:
    if not isinstance(model.layer2, BNSAELayer):
        raise ValueError(f"model {model.variant!r} has no BN-SAE second layer")
    return model.layer2


@torch.no_grad()
def mask_panels(model: EvaluationModel, x, cases=None, tau: float = 0.0) -> dict:
    """Fig. 3 arrays for the chosen rows of ``x``: each ``(len(cases), H)``.

    Keys: ``pre_mask`` (what the mask multiplies; ``a`` in the literal
    reading), ``mask`` (M, thresholded at ``tau``), ``masked`` (M * pre_mask)
    and ``output`` (the layer's output, ``sigm(M * a)`` in the literal
    reading), plus ``reading``.
    """
    model.eval()
    x = _t(x)
    if cases is not None:
        x = x[torch.as_tensor(np.atleast_1d(cases), dtype=torch.long)]
    layer = _bn_layer(model)
    h1 = model.hidden(x, tau or None)[0]
    out = {k: v.numpy() for k, v in layer.panels(h1, tau or None).items()}
    out["reading"] = layer.reading
    return out


@torch.no_grad()
def threshold_readout(model: EvaluationModel, x, y, tau: float) -> dict:
    """Share of mask entries kept (>= tau) over ``x``, and accuracy with the thresholded mask."""
    model.eval()
    x, y = _t(x), torch.as_tensor(np.asarray(y))
    layer = _bn_layer(model)
    h1 = model.hidden(x, tau or None)[0]
    M = layer.bn_mask(h1)
    active = float((M >= tau).float().mean()) if tau else 1.0
    acc = float((model.predict(x, tau or None) == y).float().mean())
    return {"tau": float(tau), "active_share": active, "sparsity": 1.0 - active, "accuracy": acc}


def threshold_curve(model: EvaluationModel, x, y, taus=None) -> pd.DataFrame:
    """Accuracy and mask sparsity against ``tau`` (default 0, 0.05, ..., 0.95)."""
    taus = np.round(np.arange(0, 1.0, 0.05), 2) if taus is None else taus
    return pd.DataFrame([threshold_readout(model, x, y, float(t)) for t in taus])


@torch.no_grad()
def layer2_activations(model: EvaluationModel, x, n_cases: int = 100, seed: int = 0) -> np.ndarray:
    """Layer-2 activations of ``n_cases`` rows of ``x`` drawn with ``seed``: ``(n_cases, H)``."""
    model.eval()
    x = _t(x)
    rows = np.random.default_rng(seed).choice(len(x), size=min(n_cases, len(x)), replace=False)
    return model.hidden(x[torch.as_tensor(np.sort(rows))])[1].numpy()


def sparsity_summary(acts: dict, threshold: float = 0.05) -> pd.DataFrame:
    """Per layer name: share of activations below ``threshold``, mean activation, count."""
    rows = []
    for name, a in acts.items():
        a = np.asarray(a).ravel()
        rows.append({"layer": name, "activations": a.size, f"share_below_{threshold}": float((a < threshold).mean()),
                     "mean_activation": float(a.mean()), "median_activation": float(np.median(a))})
    return pd.DataFrame(rows)
