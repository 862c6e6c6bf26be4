"""The patch's symmetries, computed in feature space (no re-extraction).

:data:`VERTEX_ORDERS` and :func:`flip_features`: the same rectangle listed in another vertex
order; :data:`PATCH_SYMMETRIES` and :func:`transform_patch`: the patch mirrored or half-turned
(docs/features.md, section 1). Used to augment positives (``bnsae.mining``) and by the search's
rerank (:func:`bnsae.features.image_symmetric_inputs`).
"""
from __future__ import annotations

import numpy as np
import torch

from ..config import CHANNELS, FeatureConfig
from ._common import default_cfg

__all__ = ["VERTEX_ORDERS", "HALF_TURN", "flip_features", "PATCH_SYMMETRIES", "transform_patch"]

# Vertex orders of one physical rectangle and what each does to the patch in the crop
# frame of geometry.rect_frames (a proper rotation, columns along p2->p1): swapping p1<->p2 (and
# p3<->p4) reverses ex and ey, a half turn; reversing the list keeps ex, ey and the
# origin, the same patch; both together: the half turn. (Before feature code version 4 the
# frame followed the winding and these orders gave mirror images.)
VERTEX_ORDERS = {"cols": (1, 0, 3, 2), "rows": (3, 2, 1, 0), "both": (2, 3, 0, 1)}
HALF_TURN = {"cols": True, "rows": False, "both": True}


def flip_features(x, mask, flip: str, cfg: FeatureConfig | None = None):
    """Features ``(N, 4032)`` of the same rectangles listed in vertex order
    :data:`VERTEX_ORDERS` ``[flip]``, computed from the features themselves: for
    ``"cols"`` and ``"both"`` the half turn (:func:`transform_patch` ``"half-turn"``), for
    ``"rows"`` the features unchanged (:data:`HALF_TURN`). Exact for the ``default``
    preset's crop frame on true rectangles (``tests/test_features.py`` checks it against
    re-extraction); the ``lenz`` preset rounds pixel positions, so there it holds up to a
    pixel. ``mask`` is turned alike."""
    if flip not in VERTEX_ORDERS:
        raise ValueError(f"flip must be one of {sorted(VERTEX_ORDERS)}, not {flip!r}")
    n = len(x)
    x = np.asarray(x, dtype=np.float32).reshape(n, -1)
    mask = np.asarray(mask, dtype=np.float32).reshape(n, -1)
    if not HALF_TURN[flip]:
        return x.copy(), mask.copy()
    return transform_patch(x, mask, "half-turn", cfg)


PATCH_SYMMETRIES = ("mirror-cols", "mirror-rows", "half-turn")
_SYMMETRY_AXES = {"mirror-cols": (-1,), "mirror-rows": (-2,), "half-turn": (-2, -1)}     # flipped patch axes
_SYMMETRY_NEGATES = {"mirror-cols": ("Nx",), "mirror-rows": ("Ny",), "half-turn": ("Nx", "Ny")}


def transform_patch(x, mask, kind: str, cfg: FeatureConfig | None = None):
    """Features ``(N, 4032)`` of the rectangles' patches mirrored or turned, computed from
    the features: ``"mirror-cols"`` mirrors the 24x24 blocks left-right and negates Nx,
    ``"mirror-rows"`` mirrors them top-bottom and negates Ny, ``"half-turn"`` does both (the
    same rectangle listed from the opposite corner, :data:`VERTEX_ORDERS` ``"cols"``). A mirror
    is the patch of the mirror-image scene: no vertex order of the rectangle gives it (the crop
    is a rotation), but the grasp is as good there. Numpy or torch in, the same kind out;
    commutes with case-wise depth whitening. ``mask`` is transformed alike. Used to augment
    positives (``bnsae.mining``) and to average the search's margins
    (:meth:`bnsae.detection.Evaluator.symmetric_margin`)."""
    if kind not in PATCH_SYMMETRIES:
        raise ValueError(f"kind must be one of {PATCH_SYMMETRIES}, not {kind!r}")
    S = default_cfg(cfg).size
    axes, neg = _SYMMETRY_AXES[kind], _SYMMETRY_NEGATES[kind]
    sign = np.ones((len(CHANNELS), 1, 1), np.float32)
    for c in neg:
        sign[CHANNELS.index(c)] = -1.0
    if torch.is_tensor(x):
        n = x.shape[0]
        xb = x.reshape(n, len(CHANNELS), S, S)
        fx = torch.flip(xb, axes) * torch.as_tensor(sign, device=x.device)
        fm = torch.flip(torch.as_tensor(mask, device=x.device).reshape(xb.shape), axes)
        return fx.reshape(n, -1), fm.reshape(n, -1)
    xb = np.asarray(x, dtype=np.float32).reshape(-1, len(CHANNELS), S, S)
    n = xb.shape[0]
    fx = np.flip(xb, axes) * sign
    fm = np.flip(np.asarray(mask, dtype=np.float32).reshape(xb.shape), axes)
    return np.ascontiguousarray(fx).reshape(n, -1), np.ascontiguousarray(fm).reshape(n, -1)
