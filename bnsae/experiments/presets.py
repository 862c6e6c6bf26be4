"""Feature presets (docs/features.md): the ``lenz`` preset checked against Lenz's own
code, and the presets compared by recognition accuracy.

The Cornell root may hold ``lenz/reference/lenz_features_*.npz``: raw patches that Lenz
et al.'s MATLAB release (``getNewFeatFromRGBD`` after ``orientedRGBDRectangle``) wrote
for some rectangles, before any whitening. :func:`reference_correlations` recomputes
those rectangles with a :class:`~bnsae.config.FeatureConfig` and compares channel by
channel, pixel for pixel in the same crop frame: per rectangle the Pearson correlation
of each 24x24 block, and the fraction of pixels where the masks, binarised at the
feature config's threshold (0.75, Lenz's), agree.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..config import CHANNELS, FeatureConfig, feature_preset, with_feature_preset
from ..features import raw_rectangle_features
from .recognition import cross_validation, load_study

REFERENCE_FILES = {"matlab-surfnorm": "lenz_features_matlab_surfnorm.npz",
                   "octave-surfnorm": "lenz_features_octave_surfnorm.npz"}

__all__ = ["REFERENCE_FILES", "reference_path", "load_reference", "reference_correlations", "PRESET_VARIANTS",
           "reference_table", "compare_presets", "presets_skip_reason"]

# the settings compared by docs/features.md: name -> (preset, overrides)
PRESET_VARIANTS = {"lenz": ("lenz", {}), "lenz+table": ("lenz", {"remove_table_plane": True}),
                   "default": ("default", {})}


def reference_path(root, variant: str = "matlab-surfnorm") -> Path:
    """``ROOT/lenz/reference/<file>`` of ``variant`` (``matlab-surfnorm`` or ``octave-surfnorm``)."""
    if variant not in REFERENCE_FILES:
        raise ValueError(f"variant must be one of {sorted(REFERENCE_FILES)}, not {variant!r}")
    return Path(root) / "lenz" / "reference" / REFERENCE_FILES[variant]


def load_reference(path) -> dict:
    """The reference arrays as channel blocks: ``image_id``, ``rect`` (N,4,2), ``x``
    (N,7,24,24) in the project's channel order with depth in metres, ``depth_mask``,
    ``colour_mask`` (N,24,24). A file without the expected arrays raises naming it."""
    path = Path(path)
    need = ("image_id", "rect", "D", "YUV", "N", "depth_mask", "color_mask")
    with np.load(path) as z:
        missing = [k for k in need if k not in z.files]
        if missing:
            raise ValueError(f"{path}: not a Lenz reference file (missing arrays {missing})")
        x = np.concatenate([z["D"][:, None] / 1000.0, z["YUV"], z["N"]], 1)
        return {"image_id": z["image_id"].astype(np.int64), "rect": z["rect"].astype(np.float32),
                "x": x.astype(np.float64), "depth_mask": z["depth_mask"], "colour_mask": z["color_mask"]}


def _rowwise_corr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a.reshape(len(a), -1) - a.reshape(len(a), -1).mean(1, keepdims=True)
    b = b.reshape(len(b), -1) - b.reshape(len(b), -1).mean(1, keepdims=True)
    den = np.sqrt((a * a).sum(1) * (b * b).sum(1))
    return np.where(den > 0, (a * b).sum(1) / np.where(den > 0, den, 1.0), np.nan)


def reference_correlations(ds, path, cfg: FeatureConfig | None = None, device="cpu") -> dict:
    """Per channel the median (and min) per-rectangle correlation between ``cfg``'s raw
    features (default: the ``lenz`` preset) and the reference file ``path``, and the
    masks' agreement. ``ds`` is the :class:`~bnsae.data.cornell.CornellDataset` the
    reference was computed on. Returns ``{"n", "median_r": {ch: r}, "min_r": {ch: r},
    "per_rect": {ch: (N,)}, "depth_mask_agree", "colour_mask_agree"}``."""
    cfg = cfg if cfg is not None else feature_preset("lenz")
    ref = load_reference(path)
    xs, ms = [], []
    order = []
    for iid in np.unique(ref["image_id"]):
        sel = np.flatnonzero(ref["image_id"] == iid)
        rec = ds.record(int(iid))
        depth = ds.load_depth(rec, source=cfg.depth_source)
        if depth is None:
            raise ValueError(f"{rec.name}: no depth, but the reference {path} has rectangles of it")
        raw = raw_rectangle_features(ds.load_rgb(rec), depth, ref["rect"][sel], np.zeros(len(sel), int), cfg,
                                     device=device)
        xs.append(raw.x.cpu().numpy())
        ms.append(raw.mask.cpu().numpy())
        order.append(sel)
    order = np.concatenate(order)
    x = np.empty((len(order),) + xs[0].shape[1:], np.float32)
    m = np.empty_like(x)
    x[order], m[order] = np.concatenate(xs), np.concatenate(ms)
    per = {ch: _rowwise_corr(x[:, c], ref["x"][:, c]) for c, ch in enumerate(CHANNELS)}
    thr = cfg.mask_threshold
    return {"n": int(len(order)),
            "median_r": {ch: float(np.nanmedian(r)) for ch, r in per.items()},
            "min_r": {ch: float(np.nanmin(r)) for ch, r in per.items()},
            "per_rect": per,
            "depth_mask_agree": float(((m[:, 0] > thr) == (ref["depth_mask"] > thr)).mean()),
            "colour_mask_agree": float(((m[:, 1] > thr) == (ref["colour_mask"] > thr)).mean())}


def reference_table(ds, root=None) -> "pd.DataFrame | None":
    """Median per-rectangle correlation per channel and mask agreement, for the ``lenz``
    preset against both reference files and the ``default`` preset (table surface off)
    against the MATLAB-surfnorm one; None when ``root`` holds no reference."""
    root = Path(root if root is not None else ds.root)
    rows = []
    for name, variant, cfg in (("lenz", "matlab-surfnorm", feature_preset("lenz")),
                               ("lenz", "octave-surfnorm", feature_preset("lenz")),
                               ("default (no table)", "matlab-surfnorm",
                                feature_preset("default", remove_table_plane=False))):
        path = reference_path(root, variant)
        if not path.is_file():
            return None
        t = reference_correlations(ds, path, cfg)
        rows.append({"preset": name, "reference": variant, **t["median_r"],
                     "depth mask agree": t["depth_mask_agree"], "colour mask agree": t["colour_mask_agree"]})
    return pd.DataFrame(rows)


def presets_skip_reason(ds, prof) -> str | None:
    """Why :func:`compare_presets` is skipped for the dataset ``ds`` under ``prof`` (None: it
    runs): more than ``ExperimentConfig.presets_max_images`` images (the 885-image twin would
    extract every preset's features and train 2 x folds networks per preset)."""
    n, cap = len(ds), prof.experiment.presets_max_images
    if n > cap:
        return (f"{n} images > ExperimentConfig.presets_max_images = {cap}: the preset comparison runs on "
                f"small sets such as the 61-image real sample (its figures: docs/features.md)")
    return None


def compare_presets(root, prof, methods=("sae-reg", "sae+bnsae"), folds: int = 5, split: str = "image",
                    variants=None, progress: bool = False) -> "pd.DataFrame":
    """Recognition accuracy of ``methods`` by ``folds``-fold cross-validation (image- or
    object-wise) for each feature setting of :data:`PRESET_VARIANTS`: one row per
    (setting, method) with mean, std and per-fold accuracies. Cached like
    :func:`bnsae.experiments.recognition.cross_validation` (the profile, features
    included, is part of every key)."""
    rows = []
    for name in (variants or PRESET_VARIANTS):
        preset, over = PRESET_VARIANTS[name]
        p = with_feature_preset(prof, preset, **over)
        study = load_study(root, p, progress)
        cv = cross_validation(study, list(methods), folds, split, 0, progress)
        for _, r in cv.iterrows():
            if r["method"] in methods:
                rows.append({"features": name, "method": r["method"], "accuracy_mean": float(r["accuracy_mean"]),
                             "accuracy_std": float(r["accuracy_std"]),
                             "per_fold": [float(v) for v in r["per_fold"]]})
    return pd.DataFrame(rows)
