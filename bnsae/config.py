"""Paper defaults and run profiles: the one place every hyperparameter lives.

Sources of the numbers (docs/method.md gives each with its equation or step):

* features: Lenz, Lee & Saxena, "Deep Learning for Detecting Robotic Grasps"
  (IJRR 2015) and their MATLAB release (24x24x7 = 4032 inputs, 4-sigma outlier
  removal, 10 mm depth-std floor, mask threshold 0.75, visible-fraction floor 0.6);
* layer 1 (SAE with multimodal group regularisation) and the fine-tuning
  schedule: Lenz et al.;
* layer 2 (BN-SAE), the 200-200 architecture, the 6326/1582 split and the
  softmax classifier: Shao et al., Sec. III and IV, Algorithm 1;
* detection search (0:15:165 degrees, 10:10:90 px windows, stride 10 px):
  Lenz et al.

A *profile* shrinks data and iterations for tests. It is chosen by the
environment variable ``BNSAE_PROFILE`` (``paper`` by default, ``ci`` for the
test suite) and read only here: the rest of the library asks
:func:`profile` and never looks at the environment itself.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path

PROFILE_ENV = "BNSAE_PROFILE"
DATA_ENV = "BNSAE_DATA"          # path to a real Cornell copy (or any Cornell-format root)
HOME_ENV = "BNSAE_HOME"          # where data/ and caches live (default: the repo checkout)
DEVICE_ENV = "BNSAE_DEVICE"      # force "cpu" or "cuda"

IMAGE_HEIGHT = 480
IMAGE_WIDTH = 640
CHANNELS = ("D", "Y", "U", "V", "Nx", "Ny", "Nz")   # feature block order, as graspModes24.mat


def unset_field(default):
    """A config field added after cache keys were first built from its class: at ``default``
    (where it changes nothing) :func:`as_dict` leaves it out, so that every key of a config
    that does not use it stays what it was."""
    return dataclasses.field(default=default, metadata={"unset": default})


# --------------------------------------------------------------------------- features
@dataclass(frozen=True)
class FeatureConfig:
    """Lenz's rectangle features (docs/method.md s.3); presets in docs/features.md.

    Build a preset with :func:`feature_preset` (``"lenz"`` also switches off the table
    surface, which Lenz's code does not have)."""
    # "default": this project's batched pipeline (mip-mapped sampling on the 24x24 grid,
    # push-pull holes, normals on the grid); "lenz": Lenz's MATLAB code as it runs (1-based
    # pixel reading, forward rotation at native resolution, outliers, hole filling and
    # normals there, Octave/MATLAB imresize bicubic + antialias, his soft masks)
    preset: str = "default"
    # lenz preset: the forward rotation leaves crop pixels without a source pixel; Lenz
    # keeps them as zeros in Y, U, V and masks them in depth (True). False fills each
    # from the mean of its assigned 3x3 neighbours, in colour and depth, before step 3.
    lenz_rotation_holes: bool = True
    size: int = 24                      # output patch side; 24*24*7 = 4032 inputs
    depth_source: str = "range"         # "range" (what d.tiff holds) or "z" (Lenz; needs a point cloud)
    # Subtract a per-image fitted table surface from the range depth before cropping: range keeps
    # the oblique table's slope, Lenz's z does not (docs/method.md s.2). On by default: it measured
    # better (docs/decisions.md, "Table surface removed before cropping").
    remove_table_plane: bool = True
    outlier_sigma: float = 4.0          # |d - mean| > 4 std masked, twice (Lenz)
    outlier_passes: int = 2
    normals: str = "patch"              # "patch" (surfnorm-like gradient) or "open3d" (3-D points)
    mask_threshold: float = 0.75        # soft masks binarised at > 0.75 (Lenz)
    depth_std_floor_m: float = 0.010    # case-wise depth whitening: divide by max(std, 10 mm) (Lenz)
    min_visible: float = 0.6            # mask rescaling: mask / max(visible fraction, 0.6) (Lenz)
    oversample: int = 1                 # crops sampled at oversample*size, then area-averaged (box filter)
    antialias: str = "mipmap"           # "mipmap": sample 2x2-area-averaged image levels matched to the
                                        # rectangle's scale (Lenz: bicubic + antialias); "none"
    mip_levels: int = 3                 # levels 1/2, 1/4, 1/8 (rectangles up to ~8*24 px long)


FEATURE_PRESETS = ("default", "lenz")


def feature_preset(name: str = "default", **overrides) -> FeatureConfig:
    """The :class:`FeatureConfig` of a named preset (``"default"`` or ``"lenz"``), with
    ``overrides`` (e.g. ``remove_table_plane=True``) applied on top."""
    if name not in FEATURE_PRESETS:
        raise ValueError(f"unknown feature preset {name!r}; choose from {FEATURE_PRESETS}")
    base = {"lenz": {"preset": "lenz", "remove_table_plane": False}}.get(name, {})
    return FeatureConfig(**{**base, **overrides})


def with_feature_preset(prof: "Profile", preset: str | None = None, **overrides) -> "Profile":
    """``prof`` with its features switched to ``preset`` (keeping the profile's patch size,
    depth source and whitening constants) and ``overrides`` applied; unchanged when both
    are empty."""
    if preset is None and not overrides:
        return prof
    base = prof.features
    if preset is None:
        return dataclasses.replace(prof, features=dataclasses.replace(base, **overrides))
    keep = {k: getattr(base, k) for k in ("size", "depth_source", "mask_threshold", "depth_std_floor_m",
                                          "min_visible")}
    return dataclasses.replace(prof, features=feature_preset(preset, **{**keep, **overrides}))


# --------------------------------------------------------------------------- synthetic data
@dataclass(frozen=True)
class SynthConfig:
    """The synthetic Cornell twin written by :mod:`bnsae.data.twin`."""
    images: int = 885                   # Cornell's size (885 images, ~8000 rectangles)
    pointclouds: int = 20               # how many images also get a pcdNNNN.txt point cloud (~10 MB each; FPFH ~2.5 s each)
    backgrounds: int = 11
    seed: int = 0


# --------------------------------------------------------------------------- models
@dataclass(frozen=True)
class SAEConfig:
    """Layer 1: sparse autoencoder with multimodal group regularisation (Lenz; docs/method.md s.4)."""
    hidden: int = 200
    sparsity_lambda: float = 3.0        # lambda * sum sqrt(h^2 + 1e-5)
    sparsity_eps: float = 1e-5
    weight_l1: float = 3e-4             # * N * sum sqrt(W^2 + 1e-7)
    weight_eps: float = 1e-7
    group_weight: float = 0.01          # * N * L_W
    group_s: float = 200.0              # smooth-max sharpness (pretraining)
    group_beta: float = 1e15            # log(1 + beta m^2) (pretraining)
    init_std: float = 0.01
    target_preact_std: float = 1.5      # post-pretraining rescale (Lenz)
    target_mean_activation: float = 0.15


@dataclass(frozen=True)
class BNSAEConfig:
    """Layer 2: BN-masked sparse autoencoder, eqs. (5)-(10) of Shao et al."""
    hidden: int = 200
    bn_eps: float = 1e-5
    bn_momentum: float = 0.1
    weight_l1: float = 3e-4
    gamma_init: float = 1.0
    beta_init: float = 0.0


@dataclass(frozen=True)
class PlainSAEConfig:
    """Plain layer-2 SAE for the baselines: L1 activation sparsity (docs/method.md s.5).

    ``rescale``: Lenz's post-pretraining rescale, without which layer 2 is left dead
    (docs/decisions.md, "Plain layer 2 rescaled after pretraining")."""
    hidden: int = 200
    sparsity_lambda: float = 3.0
    sparsity_eps: float = 1e-5
    weight_l1: float = 3e-4
    rescale: bool = True
    target_preact_std: float = 1.5
    target_mean_activation: float = 0.15


@dataclass(frozen=True)
class TrainConfig:
    """Algorithm 1: layer-wise pretraining, softmax, optional joint fine-tuning (docs/method.md s.6).

    ``optimizer``: "adam" (mini-batch; ``adam_*`` epochs per stage) or "lbfgs" (full batch, as Lenz);
    the softmax stage is full-batch L-BFGS either way. The measurements behind the defaults are in
    docs/decisions.md, "Training settings"."""
    optimizer: str = "adam"             # "adam" (mini-batch) or "lbfgs" (full batch, as Lenz)
    pretrain_iters: int = 200           # L-BFGS iterations per autoencoder layer (Lenz)
    finetune_epochs: int = 10           # L-BFGS: 10 epochs of joint fine-tuning (Lenz) ...
    iters_per_epoch: int = 10           # ... of 10 iterations each
    finetune: bool = True
    softmax_l2: float = 1e-6
    softmax_max_iters: int = 1000       # softmax stage: full-batch L-BFGS (any optimizer) until convergence ...
    softmax_tol: float = 1e-6           # ... = largest |gradient| entry / N below this (or no progress)
    finetune_group_s: float = 300.0     # L_W sharpness in fine-tuning (Lenz)
    finetune_group_beta: float = 5e4
    finetune_l2: float = 1e-6           # * N * sum W^2 over W1, W2, W3 in fine-tuning
    finetune_weight_l1: float = 1e-6    # * N * sum sqrt(W^2 + 1e-7) over W1, W2 in fine-tuning ("small")
    finetune_group_weight: float = 1e-5  # * N * L_W(W1; s=300, beta=5e4) in fine-tuning ("small")
    lbfgs_history: int = 50             # L-BFGS memory (pairs)
    adam_lr: float = 1e-3
    adam_batch: int = 256
    adam_min_batches: int = 25          # smaller batch where N / adam_batch < 25 (Cornell: 6326/256 = 25)
    adam_epochs: int = 30               # epochs per autoencoder layer with Adam
    adam_finetune_epochs: int = 10      # epochs of joint fine-tuning with Adam
    adam_finetune_lr: float = 3e-4      # Adam learning rate of fine-tuning (chosen by validation, docs/decisions.md)
    seed: int = 0
    # The patch's symmetries (bnsae.features.PATCH_SYMMETRIES; docs/features.md, section 1): a grasp
    # reflected across the gripper's closing axis or along the plates is a grasp of the mirrored
    # object, the half turn the same rectangle from the opposite corner. One mechanism
    # (bnsae.features.symmetries): with symmetry_train every set Algorithm 1 trains on (labelled
    # rectangles, mined windows, positives and negatives, the autoencoders' pretraining) gets each
    # row's transforms with its label, the whitener fitted on them too; with symmetry_test a network
    # scores a rectangle by its mean logit margin over the patch and its transforms, as the search's
    # rerank does. Off by default: on 3 x 5 object-wise folds of the sample, training and test copies
    # move sae+bnsae by +1.77 [-0.43, +3.81] points and sae-reg by +1.42 [-0.54, +3.29], inside the
    # noise, for four times the training rows (docs/decisions.md, "Patch symmetries").
    symmetries: tuple = ("mirror-cols", "mirror-rows", "half-turn")
    symmetry_train: bool = False
    symmetry_test: bool = False
    # Unlabelled pretraining (bnsae.unlabelled; docs/decisions.md, "Unlabelled pretraining"): layer 1
    # and the second layer are autoencoders, so with unlabelled_per_image > 0 their pretraining also
    # takes that many search windows of each training image, drawn at random, without labels; the
    # softmax and the fine-tuning see the labelled rows only. Off (0, the paper's training): on 3 x 5
    # object-wise folds of the sample, 50 or 200 windows an image move sae+bnsae's recognition by
    # -0.71 [-2.42, +0.99] and -0.78 [-2.65, +1.20] points, inside the noise.
    unlabelled_per_image: int = unset_field(0)


# --------------------------------------------------------------------------- detection
@dataclass(frozen=True)
class SearchConfig:
    """Lenz's one-pass search and two-pass cascade (docs/method.md s.8)."""
    angles_deg: tuple = tuple(range(0, 180, 15))     # 0:15:165
    heights: tuple = tuple(range(10, 100, 10))       # 10:10:90 px
    widths: tuple = tuple(range(10, 100, 10))        # 10:10:90 px, width >= height
    stride: int = 10
    # Which windows are kept (bnsae.detection.search_windows):
    #   "band":     the object covers >= min_band_fraction of the window's middle band, the central
    #               band_fraction of the opening between the plates, over the plates' full length;
    #               the plates themselves may stand off the object (thin objects, docs/decisions.md);
    #   "coverage": Lenz's rule, >= min_object_fraction of the whole window on the object.
    candidate_rule: str = "band"
    band_fraction: float = 0.5
    min_band_fraction: float = 0.4
    min_object_fraction: float = 0.5
    # What the one-pass search ranks on (bnsae.detection.detect): "position" = each window's logit
    # margin averaged with its neighbours one stride away (same angle and size, 3x3 in the rotated
    # frame): a grasp that stays good when the gripper lands a little off; "plates" = the two
    # neighbours along the plates only; "none" = the margin itself. Chosen by cross-validation on
    # the real sample (docs/decisions.md).
    smooth: str = "position"
    # Then the best rerank_top windows are rescored by the mean logit margin over the patch, its
    # two mirrors and its half turn (the search-trained evaluator is taught all four as the same
    # grasp) and ranked on that; 0 = off. Measured in docs/decisions.md.
    rerank_top: int = 300
    background_threshold: float = 100.0              # sum |RGB - background| > 100
    border: int = 100
    pad: int = 20
    depth_min_height_m: float = 0.008                # no background: object = >= 8 mm above the fitted table
    cascade_hidden: int = 50
    cascade_keep: int = 100
    batch: int = 2048                                # candidates per forward pass (features in chunks of at most 1024)


@dataclass(frozen=True)
class MiningConfig:
    """The evaluator trained for the search (``bnsae.mining``): the labelled rectangles plus
    windows of the *training* images' own search, in rounds of hard-negative mining
    (Dalal & Triggs 2005; Felzenszwalb et al.'s DPM). Counts are per training image."""
    rounds: int = 1                  # hard-negative rounds after the initial model
    random_negatives: int = 30       # initial model: random search windows that fail the metric
    hard_negatives: int = 30         # each round: the highest-margin windows that fail the metric
    search_positives: int = 5        # search windows that pass the metric join the positives ...
    search_positive_iou: float = 0.4  # ... when their IoU with a labelled positive is above this
    jitter: int = 2                  # jittered copies of each labelled positive (kept only if they pass the metric)
    jitter_px: float = 3.0           # centre shift (px, uniform in +-)
    jitter_deg: float = 7.5          # angle change (degrees, uniform in +-)
    jitter_scale: float = 0.1        # width and height scale (uniform in 1 +- this)
    max_images: int | None = 60      # training images searched for windows (a seeded choice; None = all):
                                     # the real sample's folds have ~49, the synthetic paper set ~700


# --------------------------------------------------------------------------- baselines
@dataclass(frozen=True)
class BaselineConfig:
    """Table I baselines (docs/method.md s.7): shape-only, Jiang-style hand-crafted, +FPFH, linear SVM.

    The Jiang et al. 2011 numbers here are recalled approximations, not theirs.
    """
    crop_size: int = 24                 # response maps sampled on a 24x24 grid per rectangle (3 parts of 8 columns)
    filter_bins: int = 5                # coarse histogram bins per filter response and part (Jiang: ~5)
    depth_bins: int = 15                # coarse histogram bins of depth relative to the rectangle median (Jiang: ~15)
    edge_sigma_across: float = 1.0      # oriented edge filters: derivative-of-Gaussian, 5x5, sigma across the edge ...
    edge_sigma_along: float = 2.0       # ... and along it (px)
    svm_C: float = 0.01                 # LinearSVC C on standardised features (chosen on the real sample, see baselines.py)
    svm_max_iter: int = 20000
    shape_C: float = 1.0                # logistic regression of the shape-only baseline
    fpfh_source: str = "cloud"          # "cloud": pcdNNNN.txt only, other images skipped; "depth": back-project d.tiff
    fpfh_stride: int = 2                # FPFH on every 2nd pixel's point (rows and columns)
    fpfh_normal_radius_m: float = 0.01  # normals: hybrid KD search radius (m), 30 neighbours at most
    fpfh_radius_m: float = 0.025        # FPFH: hybrid KD search radius (m), 100 neighbours at most
    intrinsics: tuple = (525.0, 525.0, 319.5, 239.5)   # fx, fy, cx, cy assumed for fpfh_source="depth" (Kinect v1 default)
    images_per_batch: int = 4           # images whose 17 response maps are held at once


# --------------------------------------------------------------------------- experiments
@dataclass(frozen=True)
class ExperimentConfig:
    seeds: tuple = (0, 1, 2)
    test_fraction: float = 0.2          # the paper's random 6326/1582 split
    folds: int = 5
    # Detection searches every held-out image in principle; to keep the paper
    # profile inside its time budget on 2 CPU cores, at most this many held-out
    # images per fold are searched (a seeded random choice; None = all).
    detection_images_per_fold: int | None = 20
    detection_methods: tuple = ("sae-reg", "sae+bnsae", "bnsae+bnsae")
    # "mined": the evaluator trained for the search (bnsae.mining); "paper": labelled rectangles
    # only. Chosen by cross-validation on the real sample (docs/decisions.md).
    detector: str = "mined"
    # The claims table (bnsae.experiments.claims) is scored on the paper's split and, for a
    # dataset of at most this many images (the 61-image real sample), also by k-fold
    # image-wise cross-validation (k = folds); larger sets skip it to keep the time budget.
    claims_folds_max_images: int = 100
    # Notebook 02's comparison of the feature presets (k-fold, every preset's features, the
    # lenz preset ~12x slower to extract) runs on datasets of at most this many images: the
    # real sample, where the presets differ (docs/features.md); larger sets skip it and say so.
    presets_max_images: int = 100
    # Notebook 07's ablation of the patch symmetries (object-wise folds, three configurations, the
    # train copies quadrupling the training rows) runs on datasets of at most this many images: on
    # the 885-image twin at the paper's sizes its cell took 523 s of a 4,312 s main job on a 2-core
    # machine (matmul peak 168-178 GFLOP/s); the decision it informs is made on the real sample
    # (docs/decisions.md, "Patch symmetries"). Larger sets skip it and say so.
    ablation_max_images: int = 100


@dataclass(frozen=True)
class CalibrationConfig:
    """Calibration of a root against the real sample (:mod:`bnsae.experiments.calibration`, issue 12)."""
    folds: int = 5                      # image-wise k-fold recognition rows (Lenz's protocol)
    seed: int = 0                       # fold assignment and image samples
    # Images whose depth statistics are measured (a seeded sample; None = all). All in the paper
    # profile: on the 885-image twin, 60-image samples (seeds 0-4) put the object-size median
    # anywhere from 2573 to 3380 px, against 2924 px over all images (docs/twin.md).
    depth_images: int | None = None
    logreg_C: float = 0.01              # logistic regression on the 4032 features (as benchmarks/features.py)
    networks: tuple = ("sae-reg", "sae+bnsae", "bnsae+bnsae")   # network rows of the recognition table
    # Hand-crafted baseline of the recognition table (image-wise folds, like every row): the
    # Jiang-style features with a linear SVM (docs/twin.md, "The rows"). A few seconds a sample.
    baselines: tuple = ("jiang",)
    # The twin's recognition rows are measured on seeded samples of as many images as the
    # reference root has (the real sample: 61), ``size_samples`` of them, averaged: accuracy
    # grows with training images, so the full 885-image twin (about 700 training images a
    # fold against 49) would look easier than its images are. False: the twin's own images.
    # Five samples, against three fold assignments below: bnsae+bnsae's samples of the twin spread
    # 3.0 points (20 samples, 77.6% to 90.6%), its fold assignments of the real sample 1.3, so the
    # twin's mean has a standard error near 1.3 points and the real mean's near 0.75, both well inside
    # the rows' 3-point tolerance. Ten samples and five assignments halve those errors for 225
    # trainings instead of 120: 17 of the main job's 72 minutes on a 2-core machine (matmul peak
    # 170 GFLOP/s; docs/twin.md, "Five samples, three fold assignments").
    match_size: bool = True
    size_samples: int = 5
    # A root's own recognition rows (the real sample's) are the mean over this many fold
    # assignments (seeds ``seed``, ``seed + 1``, ...): on the real sample one assignment alone
    # moves bnsae+bnsae by 4.1 points (88.0 with seed 0, 83.9 with seed 1; docs/twin.md).
    fold_seeds: int = 3


@dataclass(frozen=True)
class Profile:
    """A named bundle of the configs above."""
    name: str
    synth: SynthConfig = field(default_factory=SynthConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    sae: SAEConfig = field(default_factory=SAEConfig)
    bnsae: BNSAEConfig = field(default_factory=BNSAEConfig)
    plain_sae: PlainSAEConfig = field(default_factory=PlainSAEConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    mining: MiningConfig = field(default_factory=MiningConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    baselines: BaselineConfig = field(default_factory=BaselineConfig)


PROFILES = {
    "paper": Profile(name="paper"),
    "ci": Profile(
        name="ci",
        synth=SynthConfig(images=60, pointclouds=3, backgrounds=4),
        sae=SAEConfig(hidden=64),
        bnsae=BNSAEConfig(hidden=64),
        plain_sae=PlainSAEConfig(hidden=64),
        train=TrainConfig(pretrain_iters=30, finetune_epochs=2, iters_per_epoch=10, adam_epochs=8,
                          adam_finetune_epochs=3),
        search=SearchConfig(angles_deg=tuple(range(0, 180, 30)), heights=(20, 40, 60),
                            widths=(20, 40, 60, 80), stride=20, cascade_hidden=16, cascade_keep=50),
        mining=MiningConfig(random_negatives=10, hard_negatives=10, search_positives=2, jitter=1, max_images=6),
        experiment=ExperimentConfig(seeds=(0,), folds=3, detection_images_per_fold=3, claims_folds_max_images=0),
    ),
}
# The course's profile (``bash scripts/run.sh lab``): the CI sizes under their own name, with one
# hard-negative round, so that a lesson runs while it is read (each at most 3 minutes on 2 cores on the
# default data; notebooks/README.md gives the seconds per lesson) and its caches are its own.
PROFILES["lesson"] = dataclasses.replace(PROFILES["ci"], name="lesson")
# CI trains the search's evaluator without the hard-negative round (a second search and Algorithm 1
# run per fold and method, in notebook 09 and each whole-suite reproduce test; tests/test_mining.py
# and tests/test_shared_work.py run the rounds), and every network with 5 Adam epochs a layer and 2
# of fine-tuning: the tests check what the code computes, the lessons keep the longer training.
PROFILES["ci"] = dataclasses.replace(
    PROFILES["ci"], mining=dataclasses.replace(PROFILES["ci"].mining, rounds=0),
    train=dataclasses.replace(PROFILES["ci"].train, adam_epochs=5, adam_finetune_epochs=2))

# Kept beside PROFILES, not inside Profile: every prediction cache key holds the profile (less
# detection, recognition_key), and a new Profile field would invalidate them all.
CALIBRATION = {"paper": CalibrationConfig(), "ci": CalibrationConfig(depth_images=12, networks=(), size_samples=1,
                                                                          fold_seeds=1)}
CALIBRATION["lesson"] = CALIBRATION["ci"]


def calibration(prof: "Profile | None" = None) -> CalibrationConfig:
    """The calibration settings of a profile (by its name; unknown names get the paper's)."""
    prof = prof or profile()
    return CALIBRATION.get(prof.name, CalibrationConfig())


def profile(name: str | None = None) -> Profile:
    """The active profile: ``name``, else ``$BNSAE_PROFILE``, else ``paper``."""
    if isinstance(name, Profile):
        return name
    name = name or os.environ.get(PROFILE_ENV, "paper")
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown profile {name!r} (set {PROFILE_ENV} to one of {sorted(PROFILES)})") from None


def as_dict(cfg) -> dict:
    """A config dataclass as a plain JSON-able dict (tuples become lists), less the
    :func:`unset_field` fields at their default: what cache keys are built from."""
    d = dataclasses.asdict(cfg)
    _drop_unset(cfg, d)
    return d


def _drop_unset(obj, d: dict) -> None:
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if "unset" in f.metadata and v == f.metadata["unset"]:
            d.pop(f.name)
        elif dataclasses.is_dataclass(v):
            _drop_unset(v, d[f.name])


# What recognition (Tables I and III, the claims' predictions) never reads: the detection
# search, the mining of its evaluator and the detection experiment's own settings.
_NOT_RECOGNITION = ("search", "mining")
_NOT_RECOGNITION_EXPERIMENT = ("detection_images_per_fold", "detection_methods", "detector", "presets_max_images",
                               "ablation_max_images")


def recognition_key(prof: "Profile") -> dict:
    """The part of ``prof`` a recognition prediction depends on, as a cache key: the whole
    profile less :class:`SearchConfig`, :class:`MiningConfig` and the detection fields of
    :class:`ExperimentConfig`, so that tuning detection keeps Table I's cached predictions (the
    search stays in where ``TrainConfig.unlabelled_per_image`` pretrains on its windows)."""
    d = as_dict(prof)
    for k in _NOT_RECOGNITION:
        if not (k == "search" and prof.train.unlabelled_per_image):    # the unlabelled windows are the search's
            d.pop(k)
    for k in _NOT_RECOGNITION_EXPERIMENT:
        d["experiment"].pop(k)
    return d


# --------------------------------------------------------------------------- paths
def home() -> Path:
    """Where ``data/`` (synthetic set, caches) lives.

    ``$BNSAE_HOME`` if set, else the checkout this package was imported from
    (the folder holding ``pyproject.toml``), else ``~/.cache/bnsae``. Never the
    current working directory: nbmake runs each notebook from its own folder.
    """
    env = os.environ.get(HOME_ENV)
    if env:
        return Path(env).expanduser().resolve()
    repo = Path(__file__).resolve().parents[1]
    if (repo / "pyproject.toml").is_file():
        return repo
    return Path.home() / ".cache" / "bnsae"


def data_dir() -> Path:
    return home() / "data"


def cache_dir() -> Path:
    return data_dir() / "cache"


def synthetic_root(prof: Profile | None = None) -> Path:
    prof = prof or profile()
    s = prof.synth
    return data_dir() / f"synthetic-{s.images}img-seed{s.seed}"


def real_data_root() -> Path | None:
    """A real (or user-supplied) Cornell root: ``$BNSAE_DATA``, else ``data/cornell`` if present."""
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env).expanduser().resolve()
    local = data_dir() / "cornell"
    return local if local.exists() else None


def device():
    """The torch device: ``$BNSAE_DEVICE`` if set, else CUDA when available, else CPU."""
    import torch
    forced = os.environ.get(DEVICE_ENV)
    if forced:
        return torch.device(forced)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")
