"""The patch's symmetries, computed in feature space (no re-extraction).

:data:`VERTEX_ORDERS` and :func:`flip_features`: the same rectangle listed in another vertex
order; :data:`PATCH_SYMMETRIES` and :func:`transform_patch`: the patch mirrored or half-turned
(docs/features.md, section 1); :func:`symmetric_copies` and :func:`symmetric_mean`: the one
mechanism every training path and every recognition score goes through
(``TrainConfig.symmetries``, ``symmetry_train``, ``symmetry_test``): Algorithm 1 trains on each
row and its transforms (:func:`bnsae.training.with_symmetries`, labelled rectangles and mined
windows alike, pretraining included), a network scores a rectangle by the mean logit margin over
them (:class:`bnsae.estimators.NetworkEstimator`), as the search's rerank does
(:func:`bnsae.features.image_symmetric_inputs`). Lenz's crop stays exact; the transformed copies
are explicit rows.

:data:`INVARIANCES`: cheaper, approximate invariances of a grasp patch that the same mechanism
takes by name in ``TrainConfig.symmetries``: the rectangle shifted along the gripper's closing
axis by :data:`SHIFT_PX` patch pixels (``"shift+"``, ``"shift-"``) and scaled by
:data:`ZOOM` (``"zoom-in"``, ``"zoom-out"``), computed from the patch
(:func:`shift_patch`, :func:`zoom_patch`); what the patch does not hold is masked out. Whether they
are used is decided on repeated object-wise folds (docs/decisions.md, "Patch symmetries").
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..config import CHANNELS, FeatureConfig
from ._common import default_cfg

__all__ = ["VERTEX_ORDERS", "HALF_TURN", "flip_features", "PATCH_SYMMETRIES", "INVARIANCES", "SHIFT_PX", "ZOOM",
           "transform_patch", "shift_patch", "zoom_patch", "check_symmetries", "symmetric_copies",
           "symmetric_mean"]

# Vertex orders of one physical rectangle and what each does to the patch in the crop
# frame of geometry.rect_frames (a proper rotation, columns along p2->p1): swapping p1<->p2 (and
# p3<->p4) reverses ex and ey, a half turn; reversing the list keeps ex, ey and the
# origin, the same patch; both together: the half turn.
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


# Approximate invariances (module doc): patch pixels of shift along the crop's columns (ex, the
# gripper's closing direction p1 -> p2), and the zoom factor of the patch's content. One patch
# pixel is the rectangle's longer side / 24: 1 to 4 image pixels on Cornell's 10-90 px
# rectangles, within the 3 px centre jitter of the mined positives (MiningConfig.jitter_px);
# 1.1 is their width and height jitter (MiningConfig.jitter_scale 0.1).
SHIFT_PX = 1
ZOOM = 1.1
INVARIANCES = ("shift+", "shift-", "zoom-in", "zoom-out")
_SHIFTS = {"shift+": SHIFT_PX, "shift-": -SHIFT_PX}
_ZOOMS = {"zoom-in": ZOOM, "zoom-out": 1.0 / ZOOM}


def check_patches(x, mask, cfg: FeatureConfig | None = None) -> None:
    """Raise a ValueError naming the shapes unless ``x`` and ``mask`` are the same shape
    ``(N, 7 * S * S)``: rectangle features (4032 columns at the paper's 24x24), the only input
    a patch transform has a meaning for."""
    S = default_cfg(cfg).size
    d = len(CHANNELS) * S * S
    xs, ms = tuple(np.shape(x)), tuple(np.shape(mask))
    if len(xs) != 2 or xs[1] != d:
        raise ValueError(f"patch symmetries act on rectangle features of shape (N, {d}) "
                         f"({len(CHANNELS)} channels of {S}x{S}), not on an array of shape {xs}")
    if ms != xs:
        raise ValueError(f"patch symmetries: the mask's shape {ms} differs from the features' {xs}")


def transform_patch(x, mask, kind: str, cfg: FeatureConfig | None = None):
    """Features ``(N, 4032)`` of the rectangles' patches mirrored or turned, computed from
    the features: ``"mirror-cols"`` mirrors the 24x24 blocks left-right and negates Nx,
    ``"mirror-rows"`` mirrors them top-bottom and negates Ny, ``"half-turn"`` does both (the
    same rectangle listed from the opposite corner, :data:`VERTEX_ORDERS` ``"cols"``). A mirror
    is the patch of the mirror-image scene: no vertex order of the rectangle gives it (the crop
    is a rotation), but the grasp is as good there. Numpy or torch in, the same kind out;
    commutes with case-wise depth whitening. ``mask`` is transformed alike. Used to augment
    positives (``bnsae.mining``) and to average the search's margins
    (:meth:`bnsae.detection.Evaluator.symmetric_margin`). The names of :data:`INVARIANCES`
    go to :func:`shift_patch` and :func:`zoom_patch`."""
    check_patches(x, mask, cfg)
    if kind in _SHIFTS:
        return shift_patch(x, mask, _SHIFTS[kind], cfg)
    if kind in _ZOOMS:
        return zoom_patch(x, mask, _ZOOMS[kind], cfg)
    if kind not in PATCH_SYMMETRIES:
        raise ValueError(f"kind must be one of {PATCH_SYMMETRIES + INVARIANCES}, not {kind!r}")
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


def _blocks(x, mask, cfg):
    """``(xb, mb, back)``: float32 tensors ``(N, 7, S, S)`` and the map to ``x``'s kind and shape."""
    S = default_cfg(cfg).size
    is_t = torch.is_tensor(x)
    xt = x if is_t else torch.as_tensor(np.asarray(x, dtype=np.float32))
    mt = torch.as_tensor(mask if torch.is_tensor(mask) else np.asarray(mask, dtype=np.float32), device=xt.device)
    n = xt.shape[0]
    shape = (n, len(CHANNELS), S, S)

    def back(t):
        t = t.reshape(n, -1)
        return t if is_t else t.numpy()
    return xt.reshape(shape).float(), mt.reshape(shape).float(), back


def shift_patch(x, mask, px: int, cfg: FeatureConfig | None = None):
    """The patches moved by ``px`` pixels along the crop's columns (``ex``, the gripper's
    closing axis): column ``j`` of the result is column ``j - px`` of the patch, the ``|px|``
    columns it did not hold are 0 and masked out. The patch of the rectangle shifted by
    ``-px`` patch pixels along ``p1 -> p2``, up to those columns (and, for raw features, the
    case-wise depth whitening's mean and std over the moved window). Numpy or torch in, the
    same kind out; ``px = 0`` is the identity."""
    xb, mb, back = _blocks(x, mask, cfg)
    fx, fm = torch.zeros_like(xb), torch.zeros_like(mb)
    S = xb.shape[-1]
    if abs(px) >= S:
        raise ValueError(f"shift of {px} px leaves nothing of a {S}-pixel patch")
    src = slice(0, S - px) if px >= 0 else slice(-px, S)
    dst = slice(px, S) if px >= 0 else slice(0, S + px)
    fx[..., dst] = xb[..., src]
    fm[..., dst] = mb[..., src]
    return back(fx), back(fm)


def zoom_patch(x, mask, factor: float, cfg: FeatureConfig | None = None):
    """The patches' content magnified by ``factor`` about the patch centre (bilinear, as
    ``torch.nn.functional.grid_sample`` with ``align_corners=False``): ``factor > 1`` is the
    patch of the rectangle shrunk by ``1 / factor`` about its centre, ``factor < 1`` of the
    rectangle grown by ``1 / factor``, whose border the patch did not hold: sampled there the
    values and the mask are 0 (masked out). The mask is resampled alike (soft at the edges;
    whitening binarises it). Numpy or torch in, the same kind out; ``factor = 1`` is the identity."""
    if not factor > 0:
        raise ValueError(f"zoom factor must be positive, got {factor}")
    xb, mb, back = _blocks(x, mask, cfg)
    n, c, S, _ = xb.shape
    theta = torch.tensor([[1.0 / factor, 0.0, 0.0], [0.0, 1.0 / factor, 0.0]], device=xb.device)
    grid = F.affine_grid(theta.expand(n * c, 2, 3), [n * c, 1, S, S], align_corners=False)
    res = lambda t: F.grid_sample(t.reshape(n * c, 1, S, S), grid, mode="bilinear", padding_mode="zeros",
                                  align_corners=False).reshape(n, c, S, S)
    return back(res(xb)), back(res(mb))


def check_symmetries(kinds) -> tuple:
    """``kinds`` as a tuple of distinct names of :data:`PATCH_SYMMETRIES` and :data:`INVARIANCES`
    (a clear error otherwise)."""
    kinds = tuple(kinds or ())
    bad = [k for k in kinds if k not in PATCH_SYMMETRIES + INVARIANCES]
    if bad or len(set(kinds)) != len(kinds):
        raise ValueError(f"symmetries must be distinct names of {PATCH_SYMMETRIES + INVARIANCES}, not {kinds!r}")
    return kinds


def symmetric_copies(x, mask, kinds=PATCH_SYMMETRIES, cfg: FeatureConfig | None = None):
    """``(x, mask)`` of ``N`` rectangles followed by each transform of ``kinds``
    (:func:`transform_patch`), as ``((1 + len(kinds)) N, 4032)`` rows: block 0 the rows
    themselves, block ``j`` their ``kinds[j - 1]`` transform, in the same row order (so
    labels repeat with ``np.tile`` / ``Tensor.repeat``). Numpy or torch in, the same kind out.

    Applied to network inputs (whitened features times the scaled mask) it equals the
    network inputs of the transformed features exactly when the training-set whitener is
    invariant under ``kinds`` (its mean mirrored with the normals' sign flipped, e.g. fitted
    on these copies): whitening is per entry and the scaled mask per channel block."""
    kinds = check_symmetries(kinds)
    xs, ms = [x], [mask]
    for k in kinds:
        fx, fm = transform_patch(x, mask, k, cfg)
        xs.append(fx)
        ms.append(fm)
    if torch.is_tensor(x):
        return torch.cat([a.reshape(a.shape[0], -1) for a in xs]), \
            torch.cat([torch.as_tensor(m, device=x.device).reshape(x.shape[0], -1) for m in ms])
    cat = lambda parts: np.concatenate([np.asarray(a, np.float32).reshape(len(a), -1) for a in parts])
    return cat(xs), cat(ms)


def symmetric_mean(score, x, mask, kinds=PATCH_SYMMETRIES, cfg: FeatureConfig | None = None):
    """The mean of ``score(x', mask')`` over the rectangles' patches and each transform of
    ``kinds`` (:func:`transform_patch`): the test-time use of the symmetries. ``score``
    maps features ``(N, 4032)`` and masks to ``(N,)`` scores (a logit margin: the mean margin is
    what the search's rerank ranks on). With no ``kinds``, ``score(x, mask)`` itself."""
    kinds = check_symmetries(kinds)
    total = score(x, mask)
    for k in kinds:
        total = total + score(*transform_patch(x, mask, k, cfg))
    return total / (1 + len(kinds)) if kinds else total
