"""GR-ConvNet and GG-CNN on BN-SAE's protocol: the same images, folds and rectangle metric.

:func:`modern_detection` is :func:`bnsae.experiments.detection.detection_accuracy` for the
modern detectors: k-fold cross-validation over images, image-wise or object-wise
(:func:`bnsae.data.splits.kfold_indices`, grouped by image or object id, the same seeded
assignment as the BN-SAE detection experiment), a network trained per fold on the training
images (:func:`bnsae.modern.train.train_net`), then on every held-out image one crop
(protocol ``crop``: :data:`bnsae.modern.pipeline.CROPS`), one forward pass and the grasps
at the quality map's local maxima (:func:`bnsae.modern.decode.decode_grasps`) judged by
:func:`bnsae.metrics.rectangle_metric` (IoU above 0.25, angle within 30 degrees): ``correct``
for the best grasp (top-1), ``top5`` for the five best, ``oracle`` for any of the
``max_grasps`` maxima kept (the decoding's ceiling). The result is cached
(:func:`bnsae.cache.cached`, kind ``"modern"``).
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from .. import cache, config
from ..data.cornell import load_dataset, root_fingerprint
from ..experiments.detection import image_folds
from ..metrics import ranked_figures
from ..paper import LENZ_DETECTION_RECALLED
from ..rectangles import rects_from_params
from .decode import decode_grasps
from .nets import check_method
from .pipeline import batch_tensor, check_crop, crop_affine, crop_sample, prepare_image, rects_to_image
from .settings import ModernConfig, modern_config
from .train import train_net


def fold_of_images(ds, image_ids, folds: int, split: str, seed: int) -> np.ndarray:
    """Fold index of each image id: the fold function of BN-SAE's detection experiment
    (groups are image ids for ``split="image"``, object ids for ``"object"``, dealt by
    :func:`bnsae.data.splits.kfold_indices` under ``seed``), so both meet the same folds."""
    return image_folds(ds, np.asarray(image_ids, dtype=np.int64), folds, split, seed)


def detect_grasps(net, method: str, p, cfg: ModernConfig, crop: str, device=None, num: int | None = None):
    """The grasps of prepared image ``p``: ``(rects (K, 4, 2) image px best first, quality (K,))``
    from one crop under protocol ``crop``, one forward pass and :func:`decode_grasps`."""
    device = device or next(net.parameters()).device
    out, size = cfg.input_px(method), cfg.crop(method)
    M = crop_affine(p.centres[check_crop(crop)], size, out, p.depth.shape)
    x, _ = crop_sample(p, M, out, rgb=method == "grconvnet")
    with torch.no_grad():
        maps = net(batch_tensor([x], device))[0]
    px = out / size                                           # network px per image px
    g = decode_grasps(maps, cfg.width_scale * px, cfg.quality_sigma * px, cfg.angle_sigma * px, cfg.width_sigma * px,
                      max(1, int(round(cfg.min_distance * px))), cfg.threshold, num or cfg.max_grasps,
                      cfg.height_ratio)
    rects = rects_from_params(g["cx"], g["cy"], g["theta"], g["width"], g["height"])
    return rects_to_image(M, rects), g["quality"]


def _usable(ds) -> list:
    return [r for r in ds.records if r.has_depth and len(r.pos)]


def training_subset(train_ids, n: int | None, seed: int, fold: int) -> np.ndarray:
    """``n`` of a fold's training image ids (sorted; a seeded choice, the same for every method
    at the same ``(n, seed, fold)``: the learning curve's subsets); all of them when ``n`` is
    None or not smaller."""
    train_ids = np.sort(np.asarray(train_ids, dtype=np.int64))
    if n is None or n >= len(train_ids):
        return train_ids
    if n < 1:
        raise ValueError(f"train_images must be at least 1, not {n}")
    return np.sort(np.random.default_rng([seed, fold, n]).choice(train_ids, n, replace=False))


def run_folds(folds: int, fold_ids=None) -> list:
    """The folds to run: ``fold_ids`` (sorted, each in ``range(folds)``), or all."""
    if fold_ids is None:
        return list(range(folds))
    ids = sorted({int(f) for f in fold_ids})
    if not ids or ids[0] < 0 or ids[-1] >= folds:
        raise ValueError(f"fold_ids {fold_ids} must be a non-empty choice of range({folds})")
    return ids


def _train_val(train_ids, cfg: ModernConfig, seed: int, fold: int):
    """The fold's training ids split 90/10 into (train, validation) as the releases split theirs."""
    rng = np.random.default_rng([seed, fold])
    n_val = max(1, int(round(cfg.val_fraction * len(train_ids)))) if len(train_ids) > 1 else 0
    val = set(rng.choice(train_ids, n_val, replace=False).tolist()) if n_val else set()
    return [int(i) for i in train_ids if int(i) not in val], sorted(val)


def _summary(per_image, method, crop, split, folds, seed, prof, cfg, device, ds, recs, fold, train_n,
             train_secs, curves) -> dict:
    by_fold = per_image.groupby("fold")
    acc, top5, oracle = (by_fold[c].mean() for c in ("correct", "top5", "oracle"))
    return {"method": method, "detector": f"{crop}-crop", "crop": crop, "split": split, "folds": folds,
            "seed": seed, "profile": prof.name, "images": len(per_image),
            "skipped": len(ds.records) - len(recs), "images_per_fold_cap": None, "held_out_images": len(recs),
            "fold_ids": sorted(per_image["fold"].unique().tolist()),
            "train_images_per_fold": float(np.mean([(fold != f).sum() for f in range(folds)])),
            "trained_images_per_fold": float(np.mean(train_n)),
            "accuracy_mean": float(acc.mean()), "accuracy_std": float(acc.std(ddof=0)),
            "per_fold": acc.tolist(), "mean_best_iou": float(per_image["best_iou"].mean()),
            "top5_mean": float(top5.mean()), "top5_std": float(top5.std(ddof=0)),
            "oracle_mean": float(oracle.mean()), "oracle_std": float(oracle.std(ddof=0)),
            "seconds_per_image": float(per_image["seconds"].mean()),
            "train_seconds": train_secs, "train_crops": cfg.crops(method), "release_ratio": cfg.release_ratio(method),
            "val_curve": curves, "config": dataclasses.asdict(cfg), "device": str(device),
            "lenz_recalled": LENZ_DETECTION_RECALLED[split]}


def _train_and_detect(ds, preps, ids, fold, f, method, crop, cfg, seed, device, progress, train_images):
    """One fold: train on (a subset of) its training images, detect on its held-out ones.
    ``(rows, {"fold", "train_seconds", "curve", "trained"})``."""
    subset = training_subset(ids[fold != f], train_images, seed, f)
    train_ids, val_ids = _train_val(subset, cfg, seed, f)
    t = time.perf_counter()
    net, hist = train_net(method, [preps[i] for i in train_ids], [preps[i] for i in val_ids], cfg, crop,
                          seed=seed * 1000 + f, device=device, progress=progress,
                          desc=f"train {method} fold {f + 1}/{len(set(fold.tolist()))}")
    info = {"fold": f, "train_seconds": time.perf_counter() - t, "curve": hist, "trained": len(subset)}
    rows = []
    for iid in ids[fold == f]:
        rec, p = ds.record(int(iid)), preps[int(iid)]
        t = time.perf_counter()
        rects, quality = detect_grasps(net, method, p, cfg, crop, device)
        secs = time.perf_counter() - t + (p.centre_seconds if crop == "object" else 0.0)
        rows.append({"image_id": int(iid), "object_id": rec.object_id, "object_name": rec.object_name,
                     "fold": f, **ranked_figures(rects, rec.pos), "score": float(quality[0]),
                     "n_candidates": int(len(rects)), "seconds": secs, "top": rects[0].tolist()})
    return rows, info


def _save(obj, tmp):
    Path(tmp).write_text(json.dumps({"rows": obj[0], "info": obj[1]}))


def _load(path):
    d = json.loads(Path(path).read_text())
    return d["rows"], d["info"]


def modern_detection(ds, method: str = "grconvnet", folds: int | None = None, split: str = "image",
                     crop: str = "object", prof=None, seed: int = 0, progress: bool = True, device=None,
                     cfg: ModernConfig | None = None, refresh: bool = False, train_images: int | None = None,
                     fold_ids=None):
    """Cross-validated detection (module docstring) of ``method`` (``"grconvnet"`` or
    ``"ggcnn"``) under crop protocol ``crop`` (``"object"``, the fair headline, or ``"gt"``,
    the release's), each fold cached on its own per (data, method, protocol, settings, fold),
    so that an interrupted run resumes at its first missing fold.

    Returns ``(per_image, summary)`` in the shape of
    :func:`bnsae.experiments.detection.detection_accuracy`'s: ``per_image`` one row per
    held-out image (``method, detector`` (``"<crop>-crop"``), ``image_id, object_id,
    object_name, fold, correct`` (top-1), ``top5, oracle, best_iou, first_correct_rank,
    score`` (the top grasp's quality), ``n_candidates`` (grasps decoded), ``seconds``
    (crop, forward pass and decoding, plus finding the object's centre under ``"object"``, as
    BN-SAE's search counts its object mask), ``top`` (the top-1 rectangle)); ``summary`` a dict with
    ``accuracy_mean/std`` (top-1 over folds), ``top5_mean/std``, ``oracle_mean/std``,
    ``per_fold``, ``mean_best_iou``, ``seconds_per_image``, the protocol, and the training's
    ``train_seconds`` per fold, ``train_crops``, ``release_ratio`` and ``val_curve`` (per fold,
    one row per epoch). ``cfg``: the :class:`~bnsae.modern.settings.ModernConfig` (default:
    the profile's). ``train_images``: train each fold on that many of its training images
    (:func:`training_subset`, the learning curve; ``trained_images_per_fold`` in the summary);
    None: all of them. 10% of those trained on are held out for the validation curve.
    ``fold_ids``: run only these of the ``folds`` folds (the assignment stays that of
    ``folds``; a fold's result is the same as in the full run, the same cache entry); None: all.
    """
    method, crop = check_method(method), check_crop(crop)
    prof = config.profile(prof)
    cfg = cfg or modern_config(prof)
    device = device or config.device()
    folds = int(folds or prof.experiment.folds)
    recs = _usable(ds)
    if len(recs) < folds:
        raise ValueError(f"{ds.root}: {len(recs)} images with depth and positives cannot fill {folds} folds")
    ids = np.array([r.image_id for r in recs], dtype=np.int64)
    fold = fold_of_images(ds, ids, folds, split, seed)
    preps = {}

    def build(f):
        if not preps:
            preps.update({r.image_id: prepare_image(ds, r, prof.search, prof.features.depth_source)
                          for r in tqdm(recs, desc="prepare images", unit="img", disable=not progress)})
        return _train_and_detect(ds, preps, ids, fold, f, method, crop, cfg, seed, device, progress, train_images)

    results = []
    for f in run_folds(folds, fold_ids):
        key = cache.make_key(("detection", "modern"), method=method, folds=folds, split=split, crop=crop,
                             seed=seed, fold=f, modern_config=cfg.fields(method),
                             search=config.as_dict(prof.search), depth_source=prof.features.depth_source,
                             data={"root": str(ds.root), "fingerprint": root_fingerprint(ds.root)},
                             **({} if train_images is None else {"train_images": int(train_images)}))
        results.append(cache.cached("modern", key, "json", lambda f=f: build(f), _save, _load, refresh=refresh))
    per_image = pd.DataFrame([row for rows, _ in results for row in rows])
    per_image.insert(0, "method", method)
    per_image.insert(1, "detector", f"{crop}-crop")
    infos = [info for _, info in results]
    return per_image, _summary(per_image, method, crop, split, folds, seed, prof, cfg, device, ds, recs, fold,
                               [i["trained"] for i in infos], [i["train_seconds"] for i in infos],
                               [i["curve"] for i in infos])
