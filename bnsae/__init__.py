"""bnsae: a reproduction of Shao et al., "Batch Normalization Masked Sparse
Autoencoder for Robotic Grasping Detection", on Lenz et al.'s Cornell pipeline.

Flow: data -> features -> models -> training -> detection -> experiments ->
figures/widgets. See ``docs/architecture.md``.

``from bnsae import Detector``: the trained grasp detector as a tool (:mod:`bnsae.detector`;
imported on first use, so that ``import bnsae`` loads no torch).
"""
import importlib

__version__ = "0.1.0"

__all__ = ["Detector", "Grasps", "__version__"]


def __getattr__(name):
    if name in ("Detector", "Grasps"):            # lazily: `python -m bnsae --help` loads no torch
        return getattr(importlib.import_module(".detector", __name__), name)
    raise AttributeError(f"module 'bnsae' has no attribute {name!r}")
