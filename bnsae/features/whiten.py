"""Lenz steps 7-9: whitening, channel order, mask rescaling (docs/method.md s.3).

* step 7, per rectangle: :func:`casewise_depth_whiten` (the depth block minus its masked mean,
  divided by max(masked std, 10 mm)); over the training set: :class:`FeatureWhitener`
  (fit / transform, masks binarised at > 0.75);
* step 8: the order ``D, Y, U, V, Nx, Ny, Nz``, blocks of S*S = 576, each block row-major
  (:func:`channel_slice`);
* step 9: :func:`scaled_mask` (binarised mask / max(visible fraction, 0.6)) and
  :func:`network_input` (whitened data times it).

:func:`to_network_input` is the one path from case-wise whitened features to the network's
input (steps 7-9): training (:func:`prepare_inputs`) and detection
(:func:`bnsae.features.image_rectangle_features`, :func:`~bnsae.features.image_symmetric_inputs`)
both call it, so a search window gets exactly the numbers a training rectangle would.

Masks: a ``(N, 7*S*S)`` array like the features, or the pair ``(depth mask, colour mask)``
(N,S,S) that Lenz's 7 channels use (D and the normals the depth mask, Y, U, V the colour
mask), which saves writing the 7-channel mask out. Inputs numpy or torch; outputs the same kind.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..cache import atomic_path
from ..config import CHANNELS, FeatureConfig
from ._common import default_cfg

__all__ = ["channel_slice", "binarize", "casewise_depth_whiten", "FeatureWhitener", "scaled_mask",
           "network_input", "to_network_input", "block_columns", "block_network_input", "casewise_block_whiten",
           "prepare_inputs"]

C7 = len(CHANNELS)


def channel_slice(name_or_index) -> slice:
    """Columns of channel ``D``/``Y``/.../``Nz`` (or 0..6) in a flattened (N, 4032) array (step 8)."""
    c = CHANNELS.index(name_or_index) if isinstance(name_or_index, str) else int(name_or_index)
    return slice(c * 576, (c + 1) * 576)


def _above(m: torch.Tensor, thr: float) -> torch.Tensor:
    """``m > thr`` as float32 0/1, compared straight into float32 (a bool tensor and a cast
    cost ~4x more on CPU)."""
    return torch.gt(m, thr, out=torch.empty(m.shape, dtype=torch.float32, device=m.device))


def binarize(mask, cfg: FeatureConfig | None = None):
    """Masks binarised at ``> cfg.mask_threshold`` (0.75, Lenz step 7), as float32."""
    thr = default_cfg(cfg).mask_threshold
    return _above(mask, thr) if torch.is_tensor(mask) else (np.asarray(mask) > thr).astype(np.float32)


# --------------------------------------------------------------------------- helpers
def _tensor(a) -> tuple[torch.Tensor, bool]:
    """``a`` as a float32 tensor (numpy arrays shared, not copied, where possible) and whether it was numpy."""
    if torch.is_tensor(a):
        return a.to(torch.float32), False
    a = np.ascontiguousarray(a, dtype=np.float32)
    return torch.from_numpy(a if a.flags.writeable else a.copy()), True


def _channel_masks(mask, n: int, device) -> list:
    """The 7 per-channel masks (n, S*S) of ``mask`` (module docstring: full, or the pair; or a
    list of 7 per-channel masks); channels that share a mask get the same tensor."""
    if isinstance(mask, (tuple, list)):
        items = list(mask) if len(mask) == C7 else [mask[i] for i in (0, 1, 1, 1, 0, 0, 0)]
        flat: dict = {}
        for v in items:
            if id(v) not in flat:
                flat[id(v)] = torch.as_tensor(v, device=device).reshape(n, -1)
        return [flat[id(v)] for v in items]
    m = torch.as_tensor(mask, device=device).reshape(n, C7, -1)
    return [m[:, c] for c in range(C7)]


def _per_mask(masks: list, fn) -> list:
    """``fn`` of each distinct mask of :func:`_channel_masks`, once per mask."""
    done: dict = {}
    for m in masks:
        if id(m) not in done:
            done[id(m)] = fn(m)
    return [done[id(m)] for m in masks]


def _runs(masks: list):
    """``(c0, c1, i)``: consecutive channels c0..c1-1 that share the mask masks[i]."""
    c0 = 0
    for c in range(1, len(masks) + 1):
        if c == len(masks) or masks[c] is not masks[c0]:
            yield c0, c, c0
            c0 = c


def _mul_by_channel(o: torch.Tensor, masks: list, factors: list) -> None:
    """``o`` (n,7,S*S) times ``factors[c]`` (n,S*S) per channel, in place (one op per run of
    channels sharing a mask)."""
    for c0, c1, i in _runs(masks):
        o[:, c0:c1].mul_(factors[i][:, None])


# --------------------------------------------------------------------------- step 7
def casewise_depth_whiten(x, mask, cfg: FeatureConfig | None = None, out=None):
    """Lenz step 7, per rectangle: the depth block minus its masked mean, divided by
    max(masked std, ``cfg.depth_std_floor_m`` = 10 mm); mask binarised at > 0.75.

    ``x`` (N,4032) or (N,7,S,S), numpy or torch; returns a new array of the same kind and
    shape, other channels unchanged; or writes into ``out`` (a tensor shaped like ``x``; with
    ``out=x`` in place, the other channels untouched)."""
    cfg = default_cfg(cfg)
    xt, to_np = _tensor(x)
    n = xt.shape[0]
    o = xt.clone() if out is None else out
    src = xt.reshape(n, C7, -1)[:, 0]
    od = o.view(n, C7, -1)[:, 0]
    if o is not xt and out is not None:
        o.view(n, C7, -1)[:, 1:].copy_(xt.reshape(n, C7, -1)[:, 1:])
    b = binarize(_channel_masks(mask, n, xt.device)[0], cfg)
    cnt = b.sum(1, keepdim=True).clamp_min(1.0)
    torch.sub(src, (src * b).sum(1, keepdim=True) / cnt, out=od)
    std = ((od * b).mul_(od).sum(1, keepdim=True) / cnt).sqrt().clamp_min(cfg.depth_std_floor_m)
    od.div_(std)
    return o.numpy() if to_np else o


class FeatureWhitener:
    """Training-set whitening (Lenz step 7), fitted on training data only.

    ``fit(x, mask)`` learns ``mean_`` (4032,), the masked mean of every entry over the training
    set, and ``scale_`` (7,), the masked std of each channel block after centring.
    ``transform(x, mask)`` gives ``(x - mean_) / scale_`` with entries whose mask is <=
    ``mask_threshold`` set to 0. Inputs numpy or torch (output of the same kind). Saved with a
    model via ``save``/``load``.
    """

    def __init__(self, mask_threshold: float = 0.75, channels: int = C7, min_scale: float = 1e-6):
        self.mask_threshold = float(mask_threshold)
        self.channels = int(channels)
        self.min_scale = float(min_scale)
        self.mean_: np.ndarray | None = None
        self.scale_: np.ndarray | None = None

    def fit(self, x, mask) -> "FeatureWhitener":
        x = np.asarray(x.cpu() if torch.is_tensor(x) else x, dtype=np.float64)
        m = (np.asarray(mask.cpu() if torch.is_tensor(mask) else mask) > self.mask_threshold).astype(np.float64)
        cnt = m.sum(0)
        self.mean_ = ((x * m).sum(0) / np.maximum(cnt, 1.0)).astype(np.float32)
        c = (x - self.mean_) * m
        n, d = x.shape
        c2 = (c * c).reshape(n, self.channels, -1).sum((0, 2))
        k = m.reshape(n, self.channels, -1).sum((0, 2))
        self.scale_ = np.maximum(np.sqrt(c2 / np.maximum(k, 1.0)), self.min_scale).astype(np.float32)
        return self

    def _check(self):
        if self.mean_ is None:
            raise RuntimeError("FeatureWhitener is not fitted; call fit(x_train, mask_train) first")

    def transform(self, x, mask, out=None):
        """``(x - mean_) / scale_`` times the mask binarised at ``mask_threshold``; ``x``
        (N,4032) or (N,7,S,S), ``mask`` as in the module docstring; into ``out`` when given."""
        xt, to_np = _tensor(x)
        o = self._whiten(xt, _channel_masks(mask, xt.shape[0], xt.device), out)
        return o.numpy() if to_np else o

    def _whiten(self, xt: torch.Tensor, masks: list, out, apply_mask: bool = True) -> torch.Tensor:
        """:meth:`transform` of a float32 tensor with per-channel ``masks``; ``apply_mask=False``
        leaves the masked entries for a following mask product to zero (:func:`to_network_input`)."""
        self._check()
        n, C = xt.shape[0], self.channels
        mean = torch.as_tensor(self.mean_, device=xt.device).view(C, -1)
        scale = torch.as_tensor(self.scale_, device=xt.device).view(C, 1)
        o = torch.empty(xt.shape, device=xt.device) if out is None else out
        ov = o.view(n, C, -1)
        torch.sub(xt.reshape(n, C, -1), mean, out=ov).div_(scale)
        if apply_mask:
            _mul_by_channel(ov, masks, _per_mask(masks, lambda m: _above(m, self.mask_threshold)))
        return o

    def fit_transform(self, x, mask):
        return self.fit(x, mask).transform(x, mask)

    def state_dict(self) -> dict:
        self._check()
        return {"mean_": self.mean_.copy(), "scale_": self.scale_.copy(),
                "mask_threshold": self.mask_threshold, "channels": self.channels, "min_scale": self.min_scale}

    @classmethod
    def from_state_dict(cls, state: dict) -> "FeatureWhitener":
        w = cls(mask_threshold=float(state["mask_threshold"]), channels=int(state["channels"]),
                min_scale=float(state.get("min_scale", 1e-6)))
        w.mean_ = np.asarray(state["mean_"], dtype=np.float32)
        w.scale_ = np.asarray(state["scale_"], dtype=np.float32)
        return w

    def save(self, path) -> None:
        """Write an ``.npz`` (atomically) holding :meth:`state_dict`."""
        st = self.state_dict()
        with atomic_path(Path(path)) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **{k: np.asarray(v) for k, v in st.items()})

    @classmethod
    def load(cls, path) -> "FeatureWhitener":
        with np.load(path) as z:
            return cls.from_state_dict({k: z[k] for k in z.files})

    def __repr__(self) -> str:
        fitted = "fitted" if self.mean_ is not None else "unfitted"
        return f"FeatureWhitener(mask_threshold={self.mask_threshold}, {fitted})"


# --------------------------------------------------------------------------- step 9
def _scaled_masks(masks: list, cfg: FeatureConfig) -> list:
    """Per channel: the binarised mask / max(its visible fraction, ``cfg.min_visible``)."""
    def scaled(m):
        b = _above(m, cfg.mask_threshold)
        return b.div_((b.sum(1, keepdim=True) / b.shape[1]).clamp_min_(cfg.min_visible))
    return _per_mask(masks, scaled)


def scaled_mask(mask, cfg: FeatureConfig | None = None):
    """Lenz step 9: per rectangle and channel, binarised mask / max(visible fraction, 0.6).

    ``mask`` (N, 7*S*S) numpy or torch; returns float32 (N, 7*S*S) of the same kind."""
    cfg = default_cfg(cfg)
    mt, to_np = _tensor(mask)
    n = mt.shape[0]
    out = torch.stack(_scaled_masks(_channel_masks(mt, n, mt.device), cfg), 1).reshape(n, -1)
    return out.numpy() if to_np else out


def network_input(x_white, mask, cfg: FeatureConfig | None = None, out=None):
    """Lenz step 9: whitened data times :func:`scaled_mask` of the (soft or binary) mask;
    into ``out`` (shaped like ``x_white``; may be ``x_white`` itself) when given."""
    cfg = default_cfg(cfg)
    xt, to_np = _tensor(x_white)
    n = xt.shape[0]
    o = xt.clone() if out is None else (out.copy_(xt) if out is not xt else out)
    masks = _channel_masks(mask, n, xt.device)
    _mul_by_channel(o.view(n, C7, -1), masks, _scaled_masks(masks, cfg))
    return o.numpy() if to_np else o


def to_network_input(x, mask, whitener: FeatureWhitener, cfg: FeatureConfig | None = None, out=None):
    """The network input of case-wise whitened features (Lenz steps 7-9):
    ``network_input(whitener.transform(x, mask), mask)``, float32 (N,4032), into ``out`` when given.

    The one path for training (:func:`prepare_inputs`) and detection (the features' detection
    entry points): ``x`` (N,4032) or (N,7,S,S) after :func:`casewise_depth_whiten`, ``mask`` as in
    the module docstring. Numpy or torch in, the same kind out."""
    cfg = default_cfg(cfg)
    xt, to_np = _tensor(x)
    n = xt.shape[0]
    o = torch.empty((n, xt[0].numel()), device=xt.device) if out is None else out
    masks = _channel_masks(mask, n, xt.device)                   # each distinct mask binarised once per step
    # with one threshold the scaled mask zeroes what the whitener's mask would: one product
    # fewer, the same bits ((t * b) * s == t * s where s = b / frac and b is 0 or 1)
    whitener._whiten(xt, masks, o, apply_mask=whitener.mask_threshold != cfg.mask_threshold)
    network_input(o, masks, cfg, out=o)
    return o.numpy() if to_np else o


def block_columns(block, size: int) -> np.ndarray:
    """The columns of a (N, 7*S*S) network input that hold the crop rows ``i0:i1`` and columns
    ``j0:j1`` of every channel (``block = (i0, i1, j0, j1)``; step 8's order), in the order of
    :func:`block_network_input`'s output."""
    i0, i1, j0, j1 = (int(v) for v in block)
    S = int(size)
    ii, jj = np.arange(i0, i1), np.arange(j0, j1)
    return (np.arange(C7)[:, None, None] * S * S + ii[None, :, None] * S + jj[None, None, :]).reshape(-1)


def block_network_input(x: torch.Tensor, mask, whitener: FeatureWhitener, block, cfg: FeatureConfig | None = None,
                        out: torch.Tensor | None = None, cropped: bool = False) -> torch.Tensor:
    """The columns :func:`block_columns` of :func:`to_network_input` (Lenz steps 7-9), bit for
    bit, for windows whose masks are zero outside the crop block ``(i0, i1, j0, j1)`` (the
    keep-aspect crop's padding, :func:`bnsae.features.geometry.crop_blocks`): every other column
    of their network input is zero, so the network's first layer needs only these.

    ``x`` (n,7,S,S) or (n,4032) float32 tensor after :func:`casewise_depth_whiten`, ``mask`` the
    pair (depth mask, colour mask) (n,S,S) or 7 per-channel masks; with ``cropped=True`` ``x``
    (n,7,r,c) and the pair (n,r,c) hold the block only (any strides). Returns (n, 7*r*c) float32,
    into ``out`` when given. The visible fractions of step 9 are counted over the whole crop."""
    cfg = default_cfg(cfg)
    whitener._check()
    i0, i1, j0, j1 = (int(v) for v in block)
    S = cfg.size
    n = x.shape[0]
    r, c = i1 - i0, j1 - j0
    o = torch.empty((n, C7 * r * c), device=x.device) if out is None else out
    ov = o.view(n, C7, r, c)
    mean = torch.as_tensor(whitener.mean_, device=x.device).view(C7, S, S)[:, i0:i1, j0:j1]
    scale = torch.as_tensor(whitener.scale_, device=x.device).view(C7, 1, 1)
    xb = x if cropped else x.reshape(n, C7, S, S)[:, :, i0:i1, j0:j1]
    torch.sub(xb, mean, out=ov).div_(scale)
    if cropped:
        items = [mask[i] for i in (0, 1, 1, 1, 0, 0, 0)] if len(mask) == 2 else list(mask)

        def factor(m):                                     # step 9 on the block: the same bits
            b = _above(m, cfg.mask_threshold)
            b.div_((b.sum((1, 2), keepdim=True) / float(S * S)).clamp_min_(cfg.min_visible))
            if whitener.mask_threshold != cfg.mask_threshold:
                b = b * _above(m, whitener.mask_threshold)
            return b
        _mul_by_channel(ov, items, _per_mask(items, factor))
        return o
    masks = _channel_masks(mask, n, x.device)                  # (n, S*S) each

    def factor_full(m):
        f = _scaled_masks([m], cfg)[0].view(n, S, S)[:, i0:i1, j0:j1]
        if whitener.mask_threshold != cfg.mask_threshold:
            f = f * _above(m, whitener.mask_threshold).view(n, S, S)[:, i0:i1, j0:j1]
        return f
    _mul_by_channel(ov, masks, _per_mask(masks, factor_full))
    return o


def casewise_block_whiten(d: torch.Tensor, m: torch.Tensor, cfg: FeatureConfig | None = None) -> torch.Tensor:
    """:func:`casewise_depth_whiten` (Lenz step 7, per rectangle) of the depth of crop blocks
    in place: ``d`` (n,r,c) the depth block of each window, ``m`` its depth mask there (zero
    outside the block, so the block's masked mean and std are the crop's, up to float32 rounding)."""
    cfg = default_cfg(cfg)
    b = _above(m, cfg.mask_threshold)
    cnt = b.sum((1, 2), keepdim=True).clamp_min_(1.0)
    d.sub_((d * b).sum((1, 2), keepdim=True) / cnt)
    std = ((d * b).mul_(d).sum((1, 2), keepdim=True) / cnt).sqrt_().clamp_min_(cfg.depth_std_floor_m)
    return d.div_(std)


def prepare_inputs(train, test, cfg: FeatureConfig | None = None):
    """Fit a :class:`FeatureWhitener` on the :class:`~bnsae.features.FeatureSet` ``train`` only
    and build network inputs (steps 7-9, :func:`to_network_input`).

    Returns ``(x_train, mask_train, x_test, mask_test, whitener)``: ``x`` = whitened data *
    scaled mask (N,4032) float32; ``mask`` = the scaled mask (binarised at 0.75, divided by
    max(visible fraction, 0.6)); test entries None when ``test`` is None.
    """
    cfg = default_cfg(cfg)
    w = FeatureWhitener(mask_threshold=cfg.mask_threshold).fit(train.x, train.mask)

    def build(fs):
        return to_network_input(fs.x, fs.mask, w, cfg), scaled_mask(fs.mask, cfg)

    xtr, mtr = build(train)
    xte, mte = build(test) if test is not None else (None, None)
    return xtr, mtr, xte, mte, w
