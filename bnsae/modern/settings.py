"""The modern detectors' settings: the papers' numbers, the training budget that fits this
project's CPU, and the CI profile's shrink.

Sources (docs/modern.md): GR-ConvNet, Kumra, Joshi and Sahin (IROS 2020)
and its release; GG-CNN, Morrison, Corke and Leitner (RSS 2018) and its release.

* input crops: 224 x 224 (GR-ConvNet, RGB-D), 300 x 300 (GG-CNN, depth);
* targets: each positive's centre third along the gripper axis, width = opening / 150 px;
* decoding: Gaussian smoothing sigma 2 (quality, angle) and 1 (width), local maxima at
  least 20 px apart above quality 0.2, plate length = half the opening;
* training: Adam at its default learning rate (1e-3), batches of 8, 10% of the training
  images held out for validation, random rotations and zooms. The releases draw rotations
  from the four right angles and zooms uniformly in [0.5, 1] (the crop covers that share of
  its side, magnified back): recalled from the releases, not stated in the papers.

The releases train 50 epochs of 1000 batches of 8 (400,000 crops). Two budgets here, each at
a quarter of the papers' resolution (``input_scale`` 0.25: each crop is resampled to 56 / 72 px
before the network, the field of view staying the papers' 224 / 300 image pixels):

* ``"full"`` (:data:`PAPER`, what ``detect --method`` and ``benchmarks/modern.py`` run): 60
  epochs of GR-ConvNet 40 batches (19,200 crops, the release's / 21) and of GG-CNN 120 batches
  (57,600 crops, / 7). On one thread of the 2-core development machine, with one or two other
  trainings on the cores, a GR-ConvNet fold took 419-876 s (about 340 s on 2 threads alone)
  and a GG-CNN fold 475-568 s beside one other training (530-923 s beside two). The epochs are
  where the budget check (docs/modern.md) puts them: at 30, both networks' validation loss
  still fell by up to 18% over the last ten epochs, and twice the epochs lifted the
  object-crop top-1 on the real sample's object-wise folds from 76.5 to 86.1% (GR-ConvNet,
  +8.2 points [-3.3, +19.7]) and from 44.5 to 52.8% (GG-CNN, +8.2 [-4.9, +21.3]; its
  ground-truth crop -3.3 [-14.8, +8.2]); at 60 GR-ConvNet's ground-truth-crop curves and both
  of GG-CNN's are flat, GR-ConvNet's object-crop ones still fall 1-11%, yet 90 epochs on its
  two steepest folds lowered their top-1 by 19.2 points [-34.6, -7.7];
* ``"quick"`` (:data:`QUICK`, notebook 09's comparison inside the main job, which must stay
  within its time): 10 epochs of 8 / 24 batches (640 / 1,920 crops). At that budget
  GR-ConvNet gives 6.2% top-1 on the real sample's object-wise fold 0 (81.2% at the full one):
  the notebook says so beside its table and shows the full budget's five folds from
  ``benchmarks/modern.json``.

``input_scale = 1.0`` and the release's epochs give the papers' setting (a GPU's job:
:func:`bnsae.config.device` is used when present).

:func:`modern_config` picks the profile's settings by its name (``ci``: tiny epochs and
crops, for the test suite). Kept here rather than in :mod:`bnsae.config` so that adding it
moves no cache key of the BN-SAE pipeline.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from .. import config

RELEASE_EPOCHS = 50          # both releases: 50 epochs ...
RELEASE_BATCHES = 1000       # ... of 1000 batches ...
RELEASE_BATCH = 8            # ... of 8 crops


@dataclass(frozen=True)
class ModernConfig:
    """GR-ConvNet / GG-CNN settings (module docstring gives each number's source)."""
    grconvnet_crop: int = 224            # image pixels the crop covers (Kumra et al.)
    ggcnn_crop: int = 300                # (Morrison et al., Cornell experiments)
    input_scale: float = 0.25            # network input = crop * input_scale px (1.0: the papers')
    width_scale: float = 150.0           # width map = opening (crop px at the papers' scale) / 150
    centre_fraction: float = 1 / 3       # quality drawn on the centre third of the opening
    # training
    batch: int = RELEASE_BATCH
    grconvnet_epochs: int = 60
    ggcnn_epochs: int = 60
    grconvnet_batches_per_epoch: int = 40    # 60 x 40 x 8 = 19,200 crops a fold: the release's / 21
    ggcnn_batches_per_epoch: int = 120       # 60 x 120 x 8 = 57,600 crops a fold: the release's / 7
    lr: float = 1e-3                     # Adam's default (the releases)
    val_fraction: float = 0.1            # the releases' 90/10 split of the training images
    rotations: str = "right"             # "right": 0/90/180/270 degrees; "none"
    zoom_min: float = 0.5                # zoom uniform in [zoom_min, 1] (1: no zoom)
    # decoding
    quality_sigma: float = 2.0
    angle_sigma: float = 2.0
    width_sigma: float = 1.0
    min_distance: int = 20               # px between local maxima (at the papers' scale)
    threshold: float = 0.2               # quality above which a local maximum is a grasp
    height_ratio: float = 0.5            # plate length = 0.5 * opening (GR-ConvNet's evaluation)
    max_grasps: int = 20                 # local maxima kept per image (top-1, top-5, the ceiling)

    def crop(self, method: str) -> int:
        return {"grconvnet": self.grconvnet_crop, "ggcnn": self.ggcnn_crop}[method]

    def input_px(self, method: str) -> int:
        """Network input side in pixels: the crop times ``input_scale``, rounded to the net's
        stride (4 for GR-ConvNet, 12 for GG-CNN)."""
        step = {"grconvnet": 4, "ggcnn": 12}[method]
        return max(step, int(round(self.crop(method) * self.input_scale / step)) * step)

    def epochs(self, method: str) -> int:
        return {"grconvnet": self.grconvnet_epochs, "ggcnn": self.ggcnn_epochs}[method]

    def with_epochs(self, method: str, epochs: int) -> "ModernConfig":
        """These settings with ``method`` trained for ``epochs`` epochs (a budget check's row)."""
        return dataclasses.replace(self, **{f"{method}_epochs": int(epochs)})

    def batches_per_epoch(self, method: str) -> int:
        return {"grconvnet": self.grconvnet_batches_per_epoch, "ggcnn": self.ggcnn_batches_per_epoch}[method]

    def crops(self, method: str) -> int:
        """Training crops per fold."""
        return self.epochs(method) * self.batches_per_epoch(method) * self.batch

    def fields(self, method: str) -> dict:
        """The settings ``method``'s results depend on (the other network's crop and batches
        left out, its own epochs as ``epochs``): what its cache entries are keyed by."""
        other = {"grconvnet": "ggcnn_", "ggcnn": "grconvnet_"}[method]
        out = {k: v for k, v in dataclasses.asdict(self).items()
               if not k.startswith(other) and k != f"{method}_epochs"}
        return {**out, "epochs": self.epochs(method)}

    def release_ratio(self, method: str) -> float:
        """How many times more crops the releases train on (400,000 / :meth:`crops`)."""
        return RELEASE_EPOCHS * RELEASE_BATCHES * RELEASE_BATCH / self.crops(method)


PAPER = ModernConfig()
QUICK = dataclasses.replace(PAPER, grconvnet_epochs=10, ggcnn_epochs=10, grconvnet_batches_per_epoch=8,
                            ggcnn_batches_per_epoch=24)
CI = dataclasses.replace(PAPER, input_scale=0.25, batch=2, grconvnet_epochs=2, ggcnn_epochs=2,
                         grconvnet_batches_per_epoch=2, ggcnn_batches_per_epoch=2, max_grasps=5)
MODERN = {"paper": PAPER, "ci": CI, "lesson": CI}
BUDGETS = ("full", "quick")


def modern_config(prof=None, budget: str = "full") -> ModernConfig:
    """The settings of a profile, by its name (unknown names get the paper profile's), at
    ``budget`` ``"full"`` or ``"quick"`` (module docstring; the CI and lesson profiles have
    one budget, already tiny)."""
    if budget not in BUDGETS:
        raise ValueError(f"unknown modern budget {budget!r}; choose from {BUDGETS}")
    cfg = MODERN.get(config.profile(prof).name, PAPER)
    return QUICK if budget == "quick" and cfg is PAPER else cfg
