"""Training GR-ConvNet and GG-CNN on a fold's training images, with a validation curve.

As the releases do (docs/modern.md): Adam at its default learning rate, batches of
8 crops, each crop drawn from a random training image with a random rotation and zoom
(:mod:`bnsae.modern.settings`), the paper's loss on the four maps
(:func:`bnsae.modern.nets.map_loss`), 10% of the training images held out as validation.
After every epoch the validation loss is measured on the held-out images' unaugmented crops;
the history shows whether the curve has flattened within the budget. The model kept is the
last epoch's. Deterministic under ``seed`` (initialisation, dropout and the crops drawn).
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch
from tqdm.auto import tqdm

from .. import config
from .nets import build_net, map_loss
from .pipeline import batch_tensor, crop_affine, crop_sample
from .settings import ModernConfig
from .targets import grasp_maps


def training_sample(p, method: str, cfg: ModernConfig, crop: str, rng=None):
    """``(input (C, S, S), targets (4, S, S), M)`` of prepared image ``p``: augmented when
    ``rng`` is given (a right-angle turn, a zoom in ``[zoom_min, 1]``), else the plain crop."""
    out, size = cfg.input_px(method), cfg.crop(method)
    rot, zoom = 0.0, 1.0
    if rng is not None:
        if cfg.rotations == "right":
            rot = float(rng.integers(4)) * math.pi / 2
        elif cfg.rotations != "none":
            raise ValueError(f"ModernConfig.rotations must be 'right' or 'none', not {cfg.rotations!r}")
        if cfg.zoom_min < 1:
            zoom = float(rng.uniform(cfg.zoom_min, 1.0))
    M = crop_affine(p.centres[crop], size, out, p.depth.shape, rot, zoom)
    x, rects = crop_sample(p, M, out, rgb=method == "grconvnet")
    y = grasp_maps(rects, out, cfg.width_scale * out / size, cfg.centre_fraction)
    return x, y, M


def _batch(preps, method, cfg, crop, rng, device):
    xs, ys = [], []
    for p in preps:
        x, y, _ = training_sample(p, method, cfg, crop, rng)
        xs.append(x)
        ys.append(y)
    return batch_tensor(xs, device), torch.stack(ys).to(device)


def validation_loss(net, method, val, cfg, crop, device) -> float:
    """Mean loss over the validation images' unaugmented crops (eval mode)."""
    if not val:
        return float("nan")
    net.eval()
    with torch.no_grad():
        losses = []
        for i in range(0, len(val), cfg.batch):
            x, y = _batch(val[i:i + cfg.batch], method, cfg, crop, None, device)
            losses.append(float(map_loss(method, net(x), y)) * len(x))
    net.train()
    return sum(losses) / len(val)


def train_net(method: str, train, val, cfg: ModernConfig, crop: str, seed: int = 0, device=None,
              progress: bool = False, desc: str = ""):
    """Train ``method`` on prepared images ``train``; ``val`` gives the validation curve.

    Returns ``(net, history)``: the network in eval mode and one dict per epoch (``epoch``,
    ``train_loss`` its batches' mean, ``val_loss``, ``seconds`` since the start)."""
    device = device or config.device()
    if not train:
        raise ValueError("train_net: no training image")
    torch.manual_seed(seed)
    net = build_net(method).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(seed)
    history, t0 = [], time.perf_counter()
    bar = tqdm(total=cfg.epochs(method) * cfg.batches_per_epoch(method), desc=desc or f"train {method}", unit="batch",
               disable=not progress)
    net.train()
    for epoch in range(cfg.epochs(method)):
        run = []
        for _ in range(cfg.batches_per_epoch(method)):
            pick = rng.integers(len(train), size=cfg.batch)
            x, y = _batch([train[i] for i in pick], method, cfg, crop, rng, device)
            loss = map_loss(method, net(x), y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            run.append(float(loss.detach()))
            bar.update(1)
        history.append({"epoch": epoch + 1, "train_loss": float(np.mean(run)),
                        "val_loss": validation_loss(net, method, val, cfg, crop, device),
                        "seconds": time.perf_counter() - t0})
        bar.set_postfix(train=f"{history[-1]['train_loss']:.3f}", val=f"{history[-1]['val_loss']:.3f}")
    bar.close()
    return net.eval(), history
