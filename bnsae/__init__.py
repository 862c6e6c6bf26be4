"""bnsae: a reproduction of Shao et al., "Batch Normalization Masked Sparse
Autoencoder for Robotic Grasping Detection", on Lenz et al.'s Cornell pipeline.

Flow: data -> features -> models -> training -> detection -> experiments ->
figures/widgets. See ``docs/architecture.md``.
"""
__version__ = "0.1.0"
