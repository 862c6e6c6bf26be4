"""The noise floor of a decision: repeated object-wise folds and paired bootstrap intervals.

A choice made on a small sample (the 61-image real Cornell sample: 16 objects) is judged
on object-wise k-fold cross-validation *repeated* ``R`` times, each repeat a different
grouping of the objects into folds (``kfold_indices(objects, k, seed + r)``), so that no
single lucky grouping decides. Every held-out image is scored once per repeat; the
per-image table (:func:`repeated_recognition`, :func:`repeated_detection`) keeps, per
(method, repeat, image), how many rectangles (recognition) or searches (detection) it
holds and how many came out right, so that two methods, or two configurations of one
method, can be paired image by image.

:func:`paired_difference` is the paired bootstrap over images (or objects) of the
difference of two such rows: each resample draws the images with replacement, weights
both methods' counts alike, computes per repeat the pooled accuracy difference and
averages over repeats; the interval is the resamples' central ``level`` quantile range.
Two identical configurations give a zero-width interval at zero. :func:`decide` is the
rule: adopt a change when its interval lies above zero, reject it when below, and where
it straddles zero keep the simpler of the two (docs/decisions.md, "Noise floor").

:func:`symmetry_profiles` and :func:`configurations_recognition` are the ablation of the
patch's symmetries (docs/decisions.md, "Patch symmetries"): the same study under several
training configurations, each tagged, in one per-image table to pair;
:func:`unlabelled_profiles` that of the unlabelled pretraining ("Unlabelled pretraining").
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from .. import config
from .detection import detection_results
from .recognition import Study, _base_method, cross_validation_predictions

N_BOOT = 2000
LEVEL = 0.95
DETECTION_METRICS = ("correct", "top5", "oracle")        # top-1, top-5, the search's ceiling
METRIC_NAMES = {"correct": "top-1", "top5": "top-5", "oracle": "ceiling", "accuracy": "accuracy"}
KEYS = ["method", "repeat", "image_id", "object_id"]


def repeated_recognition(study: Study, methods, k: int = 5, split: str = "object", repeats: int = 3,
                         seed: int = 0, progress: bool = False) -> pd.DataFrame:
    """Per (method, repeat, image): ``n`` test rectangles and ``accuracy`` of them correct
    (``P > 0.5`` against the label), over ``repeats`` k-fold cross-validations whose fold
    assignments use seeds ``seed, seed + 1, ...``
    (:func:`bnsae.experiments.recognition.cross_validation_predictions`, cached per fold).
    Column ``fold`` holds the image's fold in that repeat; ``attrs["train_seconds"]`` is the
    networks' training time summed over methods, repeats and folds, as measured when each was
    trained (from the prediction cache where it came from there)."""
    _check(k, repeats)
    wanted = list(dict.fromkeys(_base_method(m) for m in methods))
    frames, train_s = [], 0.0
    for r in range(repeats):
        pred = cross_validation_predictions(study, wanted, k, split, seed + r, progress)
        pred = pred[pred.method.isin(wanted) & np.isfinite(pred.score)]
        train_s += float(pred.groupby(["method", "seed"]).train_seconds.first().sum())
        pred = pred.assign(correct=((pred.score > 0.5).astype(int) == pred.label).astype(int))
        g = pred.groupby(["method", "image_id", "object_id"], sort=False)
        frames.append(g.agg(n=("correct", "size"), accuracy=("correct", "sum"), fold=("seed", "first"))
                      .reset_index().assign(repeat=r))
    out = pd.concat(frames, ignore_index=True)
    out.attrs.update(protocol=f"{repeats} x {k}-fold {split}-wise cross-validation (seeds {seed}..{seed + repeats - 1})",
                     metrics=("accuracy",), kind="recognition", train_seconds=train_s)
    return out[KEYS + ["fold", "n", "accuracy"]]


def repeated_detection(ds, methods, k: int = 5, split: str = "object", repeats: int = 3, prof=None, seed: int = 0,
                       progress: bool = False, detector: str | None = None) -> pd.DataFrame:
    """Per (method, repeat, held-out image): ``n = 1`` search and its ``correct`` (top-1),
    ``top5`` and ``oracle`` (the search's ceiling) as 0/1, and ``first_correct_rank`` (0-based
    rank of the first window that passes the metric, -1: none; ``figures.rank_table``), over ``repeats`` k-fold
    cross-validations with fold seeds ``seed, seed + 1, ...``
    (:func:`bnsae.experiments.detection.detection_results`, cached per method and repeat)."""
    _check(k, repeats)
    prof = prof or config.profile()
    frames = []
    for r in range(repeats):
        per_image, _ = detection_results(ds, list(methods), folds=k, split=split, prof=prof, seed=seed + r,
                                         progress=progress, detector=detector)
        d = per_image[["method", "image_id", "object_id", "fold", "first_correct_rank"]].copy()
        for c in DETECTION_METRICS:
            d[c] = per_image[c].astype(int).to_numpy()
        frames.append(d.assign(n=1, repeat=r))
    out = pd.concat(frames, ignore_index=True)
    out.attrs.update(protocol=f"{repeats} x {k}-fold {split}-wise cross-validation (seeds {seed}..{seed + repeats - 1})",
                     metrics=DETECTION_METRICS, kind="detection")
    return out[KEYS + ["fold", "n", *DETECTION_METRICS, "first_correct_rank"]]


def _check(k: int, repeats: int) -> None:
    if repeats < 1:
        raise ValueError(f"repeats must be at least 1, got {repeats}")
    if k < 2:
        raise ValueError(f"k must be at least 2, got {k}")


# --------------------------------------------------------------------------- configurations
def symmetry_profiles(prof, extra=None) -> dict:
    """The ablation's profiles, by name: ``"off"`` (no copies, one orientation at test time),
    ``"train"`` (``prof``'s symmetries in training only), ``"train+test"`` (in training and as
    the test-time mean), and for each ``name: kinds`` of ``extra`` (e.g.
    ``{"+shift": ("shift+", "shift-")}``, :data:`bnsae.features.symmetries.INVARIANCES`)
    ``"train+test" + name``: those kinds added to the symmetries, in training and at test time."""
    tc = prof.train
    with_train = lambda **kw: dataclasses.replace(prof, train=dataclasses.replace(tc, **kw))
    out = {"off": with_train(symmetry_train=False, symmetry_test=False),
           "train": with_train(symmetry_train=True, symmetry_test=False),
           "train+test": with_train(symmetry_train=True, symmetry_test=True)}
    for name, kinds in (extra or {}).items():
        out[f"train+test{name}"] = with_train(symmetries=tuple(tc.symmetries) + tuple(kinds),
                                              symmetry_train=True, symmetry_test=True)
    return out


def unlabelled_profiles(prof, counts) -> dict:
    """The unlabelled pretraining's profiles, by name ``"unlabelled K"``: ``prof`` with
    ``TrainConfig.unlabelled_per_image = K`` for each K of ``counts`` (0: the paper's training)."""
    return {f"unlabelled {int(k)}": dataclasses.replace(
        prof, train=dataclasses.replace(prof.train, unlabelled_per_image=int(k))) for k in counts}


def ablation_skip_reason(n_images: int, prof) -> str | None:
    """Why notebook 07 skips the symmetry ablation on a dataset of ``n_images`` images under
    ``prof`` (None: it runs): more than ``ExperimentConfig.ablation_max_images`` images."""
    cap = prof.experiment.ablation_max_images
    if n_images > cap:
        return (f"{n_images} images > ExperimentConfig.ablation_max_images = {cap}: the symmetry ablation runs "
                f"on small sets such as the 61-image real sample, where the decision is made "
                f"(docs/decisions.md, \"Patch symmetries\"; benchmarks/real_sample.py --ablation)")
    return None


def configurations_recognition(study: Study, methods, profiles: dict, k: int = 5, split: str = "object",
                               repeats: int = 3, seed: int = 0, progress: bool = False) -> pd.DataFrame:
    """:func:`repeated_recognition` of ``study`` under each profile of ``profiles`` (name ->
    :class:`bnsae.config.Profile`, same features), methods tagged ``method [name]``
    (:func:`tagged`), combined: pair two with :func:`paired_difference`."""
    tables = []
    for name, prof in profiles.items():
        if prof.features != study.prof.features:
            raise ValueError(f"profile {name!r} changes the features; configurations share the study's features")
        sub = dataclasses.replace(study, prof=prof, _cache={})
        tables.append(tagged(repeated_recognition(sub, methods, k, split, repeats, seed, progress), name))
    out = combine(*tables)
    out.attrs["train_seconds"] = sum(t.attrs["train_seconds"] for t in tables)
    return out


# --------------------------------------------------------------------------- bootstrap
def _matrices(per_image: pd.DataFrame, methods, metric: str, unit: str):
    """``(n, hits)``: arrays ``(M, R, U)`` of counts per method, repeat and unit (image or
    object), over the units every method has in every repeat it was scored in."""
    if unit not in ("image_id", "object_id"):
        raise ValueError(f"unit must be 'image_id' or 'object_id', not {unit!r}")
    missing = [m for m in methods if m not in set(per_image.method)]
    if missing:
        raise ValueError(f"no rows for {missing}; the table has {sorted(set(per_image.method))}")
    if metric not in per_image.columns:
        raise ValueError(f"no column {metric!r} in the per-image table")
    sub = per_image[per_image.method.isin(methods)]
    # pair image by image: keep (repeat, image) cells present for every method
    cells = sub.groupby(["repeat", "image_id"]).method.nunique()
    keep = cells[cells == len(set(methods))].index
    sub = sub.set_index(["repeat", "image_id"]).loc[keep].reset_index()
    units = np.sort(sub[unit].unique())
    reps = np.sort(sub.repeat.unique())
    shape = (len(methods), len(reps), len(units))
    n, hits = np.zeros(shape), np.zeros(shape)
    mi = pd.Index(list(methods)).get_indexer(sub.method)
    ri = pd.Index(reps).get_indexer(sub.repeat)
    ui = pd.Index(units).get_indexer(sub[unit])
    np.add.at(n, (mi, ri, ui), sub.n.to_numpy(float))
    np.add.at(hits, (mi, ri, ui), sub[metric].to_numpy(float))
    return n, hits, units


def _weights(n_units: int, n_boot: int, seed: int) -> np.ndarray:
    """``(1 + n_boot, U)`` resampling weights: row 0 the sample itself, then multinomial draws."""
    rng = np.random.default_rng(seed)
    W = rng.multinomial(n_units, np.full(n_units, 1.0 / n_units), size=n_boot).astype(float)
    return np.vstack([np.ones((1, n_units)), W])


def _pooled(w: np.ndarray, n: np.ndarray, hits: np.ndarray) -> np.ndarray:
    """``(B, R)``: accuracy per repeat of a resample ``w (B, U)``, pooled over its units."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return (w @ hits.T) / (w @ n.T)


def _interval(values: np.ndarray, level: float):
    lo, hi = np.nanquantile(values, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def paired_difference(per_image: pd.DataFrame, a: str, b: str, metric: str | None = None, n_boot: int = N_BOOT,
                      seed: int = 0, level: float = LEVEL, unit: str = "image_id") -> dict:
    """``a`` minus ``b`` on ``metric`` (points): the estimate, the paired bootstrap interval
    over ``unit`` s (images by default; ``"object_id"``: objects), and what it rests on.

    Per repeat the accuracy is pooled over the held-out images (each image is in one fold
    of a repeat); the estimate is the mean over repeats. Each resample draws the units with
    replacement and applies the same draw to both methods and to every repeat (an image is
    the same image in all repeats), so the interval is of the *paired* difference. Returns
    ``{"a", "b", "metric", "estimate", "low", "high", "level", "p_le_0", "units",
    "repeats", "n"}`` (``p_le_0``: the share of resamples at or below zero)."""
    metric = metric or per_image.attrs.get("metrics", ("accuracy",))[0]
    n, hits, units = _matrices(per_image, [a, b], metric, unit)
    W = _weights(len(units), n_boot, seed)
    d = 100 * np.nanmean(_pooled(W, n[0], hits[0]) - _pooled(W, n[1], hits[1]), axis=1)     # (1 + B,)
    lo, hi = _interval(d[1:], level)
    return {"a": a, "b": b, "metric": metric, "estimate": float(d[0]), "low": lo, "high": hi, "level": level,
            "p_le_0": float(np.mean(d[1:] <= 0)), "units": int(len(units)), "unit": unit,
            "repeats": int(n.shape[1]), "n": int(n[0].sum())}


def method_summary(per_image: pd.DataFrame, metrics=None, n_boot: int = N_BOOT, seed: int = 0,
                   level: float = LEVEL, unit: str = "image_id") -> pd.DataFrame:
    """One row per (method, metric): the accuracy (%) as the mean over repeats of the pooled
    held-out accuracy, its spread over repeats (``std_repeats``) and over all folds
    (``std_folds``), and its bootstrap interval over ``unit`` s (same resampling as
    :func:`paired_difference`)."""
    metrics = list(metrics or per_image.attrs.get("metrics", ("accuracy",)))
    rows = []
    for m in dict.fromkeys(per_image.method):
        sub = per_image[per_image.method == m]
        for metric in metrics:
            n, hits, units = _matrices(sub, [m], metric, unit)
            W = _weights(len(units), n_boot, seed)
            v = 100 * np.nanmean(_pooled(W, n[0], hits[0]), axis=1)
            lo, hi = _interval(v[1:], level)
            per_rep = 100 * hits[0].sum(1) / n[0].sum(1)
            folds = sub.groupby(["repeat", "fold"])[[metric, "n"]].sum()
            per_fold = 100 * folds[metric] / folds["n"]
            rows.append({"method": m, "metric": METRIC_NAMES.get(metric, metric), "mean": float(v[0]),
                         "std_repeats": float(np.std(per_rep)), "std_folds": float(np.std(per_fold)),
                         "low": lo, "high": hi, "repeats": int(len(per_rep)), "images": int(sub.image_id.nunique()),
                         "n": int(n[0].sum() / max(1, len(per_rep)))})
    return pd.DataFrame(rows)


def decide(diff: dict, simpler: bool = False) -> str:
    """The decision rule on ``a`` (the change) against ``b`` (what is): ``"adopt"`` when the
    interval lies above zero, ``"reject"`` when below; a straddling interval is neutral,
    ``"adopt (neutral, simpler)"`` when ``a`` is the simpler, else ``"keep (neutral)"``."""
    if diff["low"] > 0:
        return "adopt"
    if diff["high"] < 0:
        return "reject"
    return "adopt (neutral, simpler)" if simpler else "keep (neutral)"


def tagged(per_image: pd.DataFrame, tag: str) -> pd.DataFrame:
    """``per_image`` with every method renamed ``method [tag]`` (to pair two configurations)."""
    out = per_image.assign(method=per_image.method + f" [{tag}]")
    out.attrs.update(per_image.attrs)
    return out


def combine(*tables: pd.DataFrame) -> pd.DataFrame:
    """Per-image tables of several configurations (e.g. :func:`tagged`) in one, for pairing."""
    out = pd.concat(tables, ignore_index=True)
    out.attrs.update(tables[0].attrs)
    return out


def differences(per_image: pd.DataFrame, pairs, metrics=None, **kw) -> pd.DataFrame:
    """:func:`paired_difference` for each ``(a, b)`` of ``pairs`` and each metric, one row each."""
    metrics = list(metrics or per_image.attrs.get("metrics", ("accuracy",)))
    rows = []
    for a, b in pairs:
        for metric in metrics:
            d = paired_difference(per_image, a, b, metric, **kw)
            rows.append({**d, "metric": METRIC_NAMES.get(metric, metric), "decision": decide(d)})
    return pd.DataFrame(rows)


def format_summary(summary: pd.DataFrame) -> str:
    """The per-method figures as text lines: ``mean [low, high] (std over repeats, folds)``."""
    return "\n".join(f"{r.method:>24} {r.metric:>8}: {r.mean:6.2f} % [{r.low:6.2f}, {r.high:6.2f}]  "
                     f"(std {r.std_repeats:.2f} over {r.repeats} repeats, {r.std_folds:.2f} over folds; "
                     f"{r.images} images)" for r in summary.itertuples())


def format_differences(diffs: pd.DataFrame) -> str:
    """The paired differences as text lines: ``a - b metric: estimate [low, high] decision``."""
    return "\n".join(f"{r.a} - {r.b} {r.metric}: {r.estimate:+.2f} points [{r.low:+.2f}, {r.high:+.2f}] "
                     f"({100 * r.level:.0f}% paired bootstrap over {r.units} {r.unit.replace('_id', 's')}, "
                     f"{r.repeats} repeats): {r.decision}" for r in diffs.itertuples())
