"""Defaults shared by the feature modules: the profile's :class:`FeatureConfig` and device."""
from __future__ import annotations

import torch

from .. import config
from ..config import FeatureConfig


def default_cfg(cfg: FeatureConfig | None) -> FeatureConfig:
    """``cfg``, or the active profile's feature settings when None."""
    return cfg if cfg is not None else config.profile().features


def device_of(device) -> torch.device:
    """``device`` as a torch device, or the configured one (:func:`bnsae.config.device`) when None."""
    return torch.device(device) if device is not None else config.device()
