"""Detection experiments: cross-validated detection accuracy, Tables II and IV.

Protocol (Lenz et al.; docs/method.md s.1, s.8): k-fold cross-validation over
*images*, image-wise (each image in one fold) or object-wise (all images of an
object in one fold). Per fold, the network variant is trained (Algorithm 1)
on the rectangles of the training images, whitened with their statistics
only; then every held-out image is searched (Lenz's one-pass search,
:func:`bnsae.detection.detect`) and its top-1 rectangle, eq. (3)
``G* = argmax P(y = 1 | X)``, is judged by the rectangle metric against the
image's positives. Detection accuracy = share of correct images, reported as
mean and standard deviation over folds.

Tables II and IV of Shao et al. give, per object, the IoU of the top-1
rectangle with the best-matching positive: :func:`per_object_iou` averages
``best_iou`` over the object's held-out images and prints the paper's figures
beside ours. The paper's object names do not all occur in Cornell's ``z.txt``
("Shovel" does not, "Bulb" is ``Light_Bulb``, "Bottle" matches several
bottles): :data:`PAPER_OBJECT_NAMES` holds the mapping taken, and the output
names the Cornell objects each row averages.
"""
from __future__ import annotations

import dataclasses
import io
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from .. import cache, config
from ..data.cornell import PAPER_OBJECTS, load_dataset, root_fingerprint
from ..data.splits import kfold_indices
from ..detection import Evaluator, detect, detect_many, object_mask, search_windows
from ..estimators import NetworkEstimator
from ..features import dataset_features
from ..metrics import ranked_figures, rectangle_metric
from ..mining import search_evaluator_cached, search_evaluators_cached
from ..paper import (LENZ_DETECTION_RECALLED, LENZ_TRAIN_IMAGES_PER_FOLD, PAPER_TABLE_II, PAPER_TABLE_IV,  # noqa: F401
                     PAPER_TABLES, detection_verdict)
from ..training import with_configs
from .recognition import cv_split_key

PAPER_OBJECT_NAMES = PAPER_OBJECTS      # paper object -> z.txt names (bnsae.data.cornell)


def image_folds(ds, image_ids: np.ndarray, folds: int, split: str, seed: int):
    """Fold index of each image: groups are image ids (image-wise) or object ids (object-wise)."""
    if split == "image":
        groups = image_ids
    elif split == "object":
        oid = {r.image_id: r.object_id for r in ds.records}
        if any(oid[i] is None for i in image_ids):
            raise ValueError("object-wise folds need an object id for every image (z.txt)")
        groups = np.array([oid[i] for i in image_ids])
    else:
        raise ValueError(f"split must be 'image' or 'object', not {split!r}")
    fold = np.full(len(image_ids), -1)
    for f, (_, test) in enumerate(kfold_indices(groups, folds, seed)):
        fold[test] = f
    return fold


DETECTORS = ("mined", "paper")


def _check_detector(detector: str) -> str:
    if detector not in DETECTORS:
        raise ValueError(f"detector must be one of {DETECTORS}, not {detector!r}")
    return detector


def judge(det, pos, top_k: int = 5) -> dict:
    """The per-image detection figures of a :class:`~bnsae.detection.Detection` against the
    image's positives (:func:`bnsae.metrics.ranked_figures` of its ranked rectangles)."""
    return ranked_figures(det.rects if det.top is not None else [], pos, top_k)


def detection_accuracy(ds, method: str = "sae+bnsae", folds: int | None = None, split: str = "image",
                       prof=None, seed: int = 0, progress: bool = False, device=None,
                       images_per_fold: int | None | str = "profile", detector: str | None = None):
    """Cross-validated detection (docs/method.md s.8) of network variant ``method``.

    Returns ``(per_image, summary)``: ``per_image`` a DataFrame with one row per
    held-out image (``image_id, object_id, object_name, fold, correct,
    best_iou, score, n_candidates, seconds, top``; ``top`` the (4, 2) detected
    rectangle as nested lists, None without candidates); ``summary`` a dict
    with ``accuracy_mean``, ``accuracy_std`` (over folds), ``per_fold``
    accuracies, ``top5_mean``, ``oracle_mean``, ``mean_best_iou`` and the
    protocol. ``detector``: ``"mined"`` (the evaluator trained for the search,
    :mod:`bnsae.mining`, on the fold's training images only) or ``"paper"``
    (trained on the labelled rectangles only, the paper's protocol); default
    the profile's ``ExperimentConfig.detector``. Images without depth or
    without positive rectangles are not searched (``summary['skipped']``).
    ``images_per_fold`` caps how many held-out images of each fold are searched
    (a seeded random choice; default: the profile's
    ``ExperimentConfig.detection_images_per_fold``; None: all); training always
    uses every training image of the fold.
    """
    prof = prof or config.profile()
    detector = _check_detector(detector or prof.experiment.detector)
    return detection_accuracies(ds, [(method, detector)], folds, split, prof, seed, progress, device,
                                images_per_fold)[(method, detector)]


def _fold_evaluators(ds, pairs, f, layout, split, folds, prof, seed, device, progress) -> list:
    """Fold ``f``'s evaluator of each ``(method, detector)`` of ``pairs``, in order: the
    search-trained ones of all methods trained together (:func:`bnsae.mining.search_evaluators_cached`)."""
    fs, usable, fold_of_image, row_fold = layout
    mined = [m for m, d in pairs if d == "mined"]
    by_method = {}
    if mined:
        key = {"experiment": "detection", "split": split, "folds": folds, "fold": f}
        got = search_evaluators_cached(ds, usable[fold_of_image != f], mined, prof, seed, device, progress, key)
        by_method = {m: ev for m, (ev, _) in zip(mined, got)}
    return [by_method[m] if d == "mined" else _fold_evaluator(fs, row_fold, f, m, split, folds, prof, seed, device)
            for m, d in pairs]


def detection_accuracies(ds, pairs, folds: int | None = None, split: str = "image", prof=None, seed: int = 0,
                         progress: bool = False, device=None, images_per_fold: int | None | str = "profile") -> dict:
    """:func:`detection_accuracy` of each ``(method, detector)`` of ``pairs`` -> ``{pair: (per_image,
    summary)}``, each the same as alone: fold by fold, the fold's evaluators are built (the
    search-trained ones together) and each held-out image is searched once for all of them
    (:func:`bnsae.detection.detect_many`: one object mask, one set of candidates, one feature
    extraction). A row's ``seconds`` is the image's search time divided among the evaluators."""
    prof = prof or config.profile()
    pairs = [(m, _check_detector(d)) for m, d in pairs]
    folds = int(folds or prof.experiment.folds)
    cap = prof.experiment.detection_images_per_fold if images_per_fold == "profile" else images_per_fold
    layout = fold_setup(ds, folds, split, prof, seed, progress, device)
    _, usable, fold_of_image, _ = layout
    rows = {p: [] for p in pairs}
    bar = None
    if progress:
        n_search = sum(min(int((fold_of_image == f).sum()), cap or 10**9) for f in range(folds))
        names = ", ".join(f"{m} ({d})" for m, d in pairs)
        bar = tqdm(total=n_search, desc=f"detect {names}, {split}-wise", unit="img")
    for f in range(folds):
        evs = _fold_evaluators(ds, pairs, f, layout, split, folds, prof, seed, device, progress)
        held_out = usable[fold_of_image == f]
        if cap is not None and len(held_out) > cap:
            held_out = np.sort(np.random.default_rng([seed, f]).choice(held_out, cap, replace=False))
        for iid in held_out:
            rec = ds.record(int(iid))
            rgb, depth = ds.load_rgb(rec), ds.load_depth(rec, source=prof.features.depth_source)
            t = time.perf_counter()
            dets = detect_many(rgb, depth, evs, prof.search, background=ds.load_background(rec))
            secs = (time.perf_counter() - t) / len(evs)
            for p, det in zip(pairs, dets):
                rows[p].append({"image_id": int(iid), "object_id": rec.object_id, "object_name": rec.object_name,
                                "fold": f, **judge(det, rec.pos),
                                "score": float(det.scores[0]) if len(det.scores) else np.nan,
                                "n_candidates": det.n_candidates, "seconds": secs,
                                "top": None if det.top is None else det.top.tolist()})
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return {p: _summarise(pd.DataFrame(rows[p]), p, ds, layout, folds, split, seed, prof, cap) for p in pairs}


def _summarise(per_image, pair, ds, layout, folds, split, seed, prof, cap):
    """``(per_image, summary)`` of one ``(method, detector)``: :func:`detection_accuracy`'s."""
    method, detector = pair
    _, usable, fold_of_image, _ = layout
    per_image.insert(0, "method", method)
    per_image.insert(1, "detector", detector)
    acc = per_image.groupby("fold")["correct"].mean()
    by_fold = per_image.groupby("fold")
    summary = {"method": method, "detector": detector, "split": split, "folds": folds, "seed": seed,
               "profile": prof.name,
               "images": len(per_image), "skipped": len(ds.records) - len(usable),
               "images_per_fold_cap": cap, "held_out_images": len(usable),
               "train_images_per_fold": float(np.mean([(fold_of_image != f).sum() for f in range(folds)])),
               "accuracy_mean": float(acc.mean()), "accuracy_std": float(acc.std(ddof=0)),
               "per_fold": acc.tolist(), "mean_best_iou": float(per_image["best_iou"].mean()),
               "top5_mean": float(by_fold["top5"].mean().mean()), "top5_std": float(by_fold["top5"].mean().std(ddof=0)),
               "oracle_mean": float(by_fold["oracle"].mean().mean()),
               "oracle_std": float(by_fold["oracle"].mean().std(ddof=0)),
               "lenz_recalled": LENZ_DETECTION_RECALLED[split]}
    return per_image, summary


def search_ceiling(ds, cfg=None, prof=None, image_ids=None, progress: bool = False) -> pd.DataFrame:
    """The search's ceiling, no model involved: per image, how many candidates the search
    (:func:`bnsae.detection.search_windows`) yields and whether at least one of them
    passes the rectangle metric (``oracle``), with the best candidate's IoU.

    The share of images with ``oracle`` True bounds any evaluator's top-1 accuracy.
    ``cfg``: a :class:`~bnsae.config.SearchConfig` (default the profile's).
    """
    prof = prof or config.profile()
    cfg = cfg or prof.search
    recs = [r for r in ds.records if r.has_depth and len(r.pos)]
    if image_ids is not None:
        keep = {int(i) for i in image_ids}
        recs = [r for r in recs if r.image_id in keep]
    if progress:
        recs = tqdm(recs, desc="search ceiling", unit="img")
    rows = []
    for rec in recs:
        rgb = ds.load_rgb(rec)
        depth = ds.load_depth(rec, source=prof.features.depth_source)
        mask, region = object_mask(rgb, ds.load_background(rec), depth, cfg)
        cand = search_windows(mask, depth > 0, cfg, region)
        ok, iou = rectangle_metric(cand.rects, rec.pos) if len(cand.rects) else (np.zeros(0, bool), np.zeros(0))
        rows.append({"image_id": rec.image_id, "object_name": rec.object_name, "n_candidates": len(cand.rects),
                     "n_correct": int(np.sum(ok)), "oracle": bool(np.any(ok)),
                     "oracle_iou": float(np.max(np.where(ok, iou, 0.0))) if len(ok) else 0.0})
    return pd.DataFrame(rows)


def _fold_search_evaluator(ds, train_ids, f, method, split, folds, prof, seed, device=None, progress=False):
    """The evaluator trained for the search (:mod:`bnsae.mining`) on fold ``f``'s training
    images ``train_ids`` only (cached)."""
    key = {"experiment": "detection", "split": split, "folds": folds, "fold": f}
    return search_evaluator_cached(ds, train_ids, method, prof, seed, device, progress, key)


def _fold_evaluator(fs, row_fold, f, method, split, folds, prof, seed, device=None, sae=None, bnsae=None,
                    plain_sae=None, tag=None):
    """The fitted evaluator (whitener + network, cached) of the rectangles of every fold but ``f``.

    Where every rectangle's image is in the folds (every image has a positive) and they are
    image-wise with the profile's networks, they are the recognition cross-validation's folds
    (:func:`bnsae.experiments.recognition.cross_validation_predictions`, the same groups, count
    and seed): the network is that fold's, read from the same cache entry (its learning curve
    watches the held-out rows, which never influence the fit)."""
    train = fs.subset(np.flatnonzero((row_fold != f) & (row_fold >= 0)))
    test = None
    key = {"experiment": "detection", "split": split, "folds": folds, "fold": f}
    if tag:
        key["tag"] = tag
    elif split == "image" and (row_fold >= 0).all() and sae is bnsae is plain_sae is None:
        key, test = cv_split_key(split, folds, f, seed), fs.subset(np.flatnonzero(row_fold == f))
    net = NetworkEstimator(method, with_configs(prof, sae, bnsae, plain_sae), seed, device=device, key=key, test=test)
    return Evaluator.from_estimator(net.fit(train), batch=prof.search.batch)


def fold_setup(ds, folds: int | None = None, split: str = "image", prof=None, seed: int = 0,
               progress: bool = False, device=None):
    """``(fs, usable_image_ids, fold_of_image, row_fold)``: the cross-validation layout
    (images without depth or without positives are not usable)."""
    prof = prof or config.profile()
    folds = int(folds or prof.experiment.folds)
    fs = dataset_features(ds, prof.features, device=device, progress=progress)
    usable = sorted({int(i) for i in fs.image_ids})
    usable = np.array([i for i in usable if len(ds.record(i).pos)], dtype=np.int64)
    fold_of_image = image_folds(ds, usable, folds, split, seed)
    fold_of = dict(zip(usable.tolist(), fold_of_image.tolist()))
    row_fold = np.array([fold_of.get(int(i), -1) for i in fs.image_ids])
    return fs, usable, fold_of_image, row_fold


def fold_evaluator(ds, method: str, fold: int = 0, folds: int | None = None, split: str = "image", prof=None,
                   seed: int = 0, small: bool = False, detector: str | None = None):
    """The evaluator :func:`detection_accuracy` uses for ``fold`` (same cache entry), and the
    ids of that fold's held-out images. ``detector`` as there. ``small=True``: the
    cascade's first-pass model (``SearchConfig.cascade_hidden`` units per layer), trained
    on the fold's labelled rectangles."""
    prof = prof or config.profile()
    detector = _check_detector(detector or prof.experiment.detector)
    folds = int(folds or prof.experiment.folds)
    fs, usable, fold_of_image, row_fold = fold_setup(ds, folds, split, prof, seed)
    if detector == "mined" and not small:
        ev, _ = _fold_search_evaluator(ds, usable[fold_of_image != fold], fold, method, split, folds, prof, seed)
        return ev, usable[fold_of_image == fold]
    kw = {}
    if small:
        h = prof.search.cascade_hidden
        kw = dict(sae=dataclasses.replace(prof.sae, hidden=h), bnsae=dataclasses.replace(prof.bnsae, hidden=h),
                  plain_sae=dataclasses.replace(prof.plain_sae, hidden=h), tag=f"cascade-small-{h}")
    ev = _fold_evaluator(fs, row_fold, fold, method, split, folds, prof, seed, **kw)
    return ev, usable[fold_of_image == fold]


def per_object_iou(results, methods=None, table: str | None = "II", objects=None) -> pd.DataFrame:
    """Tables II / IV: mean top-1 IoU (%) with the best-matching positive, per object and method.

    ``results``: a per-image DataFrame with a ``method`` column (e.g. several
    :func:`detection_accuracy` outputs concatenated) or a dict ``method ->
    per-image DataFrame``. ``methods``: the columns to show (default: all, in
    order of appearance). ``table`` ``"II"`` or ``"IV"`` adds the paper's
    figures (``paper <method>``) and restricts rows to the paper's objects,
    each matched to Cornell names by :data:`PAPER_OBJECT_NAMES` (column
    ``cornell_objects``); ``table=None`` gives one row per Cornell object.
    ``images`` counts the held-out images averaged per row.
    """
    if isinstance(results, dict):
        results = pd.concat([df.assign(method=m) for m, df in results.items()], ignore_index=True)
    methods = list(methods) if methods is not None else list(dict.fromkeys(results["method"]))
    res = results[results["method"].isin(methods)]
    if table is None:
        names = objects or sorted(res["object_name"].dropna().unique())
        groups = {n: (n,) for n in names}
        paper = {}
    else:
        paper = PAPER_TABLES[table]
        names = objects or list(paper)
        groups = {n: PAPER_OBJECT_NAMES.get(n, (n,)) for n in names}
    rows = []
    for name, cornell in groups.items():
        sub = res[res["object_name"].isin(cornell)]
        row = {"object": name, "cornell_objects": ", ".join(cornell),
               "images": int(sub["image_id"].nunique()) if len(sub) else 0}
        for m in methods:
            v = sub.loc[sub["method"] == m, "best_iou"]
            row[f"{m} IoU %"] = 100.0 * float(v.mean()) if len(v) else np.nan
        for m, v in paper.get(name, {}).items():
            row[f"paper {m} %"] = v
        rows.append(row)
    return pd.DataFrame(rows).set_index("object")


def fold_evaluator_stats(ds, method: str, fold: int = 0, folds: int | None = None, split: str = "image",
                         prof=None, seed: int = 0):
    """The search-trained evaluator of ``fold`` (the cache entry :func:`detection_accuracy`
    uses) and its mining statistics (rows added per source, seconds per round)."""
    prof = prof or config.profile()
    folds = int(folds or prof.experiment.folds)
    _, usable, fold_of_image, _ = fold_setup(ds, folds, split, prof, seed)
    return _fold_search_evaluator(ds, usable[fold_of_image != fold], fold, method, split, folds, prof, seed)


def accuracy_table(summary: pd.DataFrame) -> pd.DataFrame:
    """One row per (method, detector): top-1 (the rectangle metric on the top-ranked window),
    top-5 and the search's ceiling, mean and std over folds (%), mean top-1 IoU (%), and
    Lenz et al.'s detection accuracy (recalled) for the same split."""
    t = pd.DataFrame({
        "method": summary["method"], "detector": summary["detector"], "split": summary["split"],
        "folds": summary["folds"], "images": summary["images"],
        "top-1 %": 100 * summary["accuracy_mean"], "top-1 std": 100 * summary["accuracy_std"],
        "top-5 %": 100 * summary["top5_mean"], "top-5 std": 100 * summary["top5_std"],
        "ceiling %": 100 * summary["oracle_mean"], "mean top-1 IoU %": 100 * summary["mean_best_iou"],
        "Lenz et al. top-1 % (recalled)": 100 * summary["lenz_recalled"]})
    return t.reset_index(drop=True)


def detection_facts(summary: pd.DataFrame, split: str) -> dict:
    """The facts the report reads: ``accuracy`` (method -> [mean, std]) of the first detector
    in ``summary`` and ``by_detector`` (detector -> method -> top-1/top-5/ceiling/IoU)."""
    first = summary["detector"].iloc[0]
    by = {}
    for d, g in summary.groupby("detector", sort=False):
        by[d] = {m: {"top1": [float(r.accuracy_mean), float(r.accuracy_std)],
                     "top5": [float(r.top5_mean), float(r.top5_std)],
                     "oracle": [float(r.oracle_mean), float(r.oracle_std)],
                     "mean_best_iou": float(r.mean_best_iou)} for m, r in zip(g["method"], g.itertuples())}
    main = summary[summary["detector"] == first]
    return {"folds": int(summary["folds"].iloc[0]), "split": split, "detector": first,
            "images_per_fold_cap": summary["images_per_fold_cap"].iloc[0],
            "lenz_recalled": LENZ_DETECTION_RECALLED[split],
            "accuracy": {m: [float(a), float(s)] for m, a, s in
                         zip(main["method"], main["accuracy_mean"], main["accuracy_std"])},
            "by_detector": by}


def iou_table(per_image: pd.DataFrame, methods, table: str, detectors=DETECTORS) -> pd.DataFrame:
    """Table II or IV: per object, the first detector's mean top-1 IoU (%) under each method's
    name, the other detectors' as ``<method> (<detector> detector)``, then the paper's."""
    parts, paper = [], None
    for k, d in enumerate(detectors):
        sub = per_image[per_image["detector"] == d]
        if not len(sub):
            continue
        t = per_object_iou(sub, methods, table=table)
        ren = {f"{m} IoU %": (m if k == 0 else f"{m} ({d} detector)") for m in methods}
        t = t.rename(columns=ren)
        first = paper is None
        parts.append(t[(["cornell_objects", "images"] if first else []) + list(ren.values())])
        if first:
            paper = t[[c for c in t.columns if c.startswith("paper ")]]
    return pd.concat(parts + ([paper] if paper is not None else []), axis=1)


# --------------------------------------------------------------------------- cached runs, CLI
def _dataset_key(ds) -> dict:
    return {"root": str(ds.root), "fingerprint": root_fingerprint(ds.root)}


def _save_run(obj, tmp) -> None:
    per_image, summary = obj
    Path(tmp).write_text(json.dumps({"per_image": per_image.to_json(orient="split", index=False),
                                     "summary": summary}))


def _load_run(path):
    d = json.loads(Path(path).read_text())
    return pd.read_json(io.StringIO(d["per_image"]), orient="split"), d["summary"]


def detection_results(ds, methods=None, folds: int | None = None, split: str = "image", prof=None,
                      seed: int = 0, progress: bool = True, detector: str | None = None, detectors=None):
    """:func:`detection_accuracy` for each method (and each of ``detectors``, default
    ``[detector]``), cached per (data, method, detector, protocol, profile); the pairs not in
    the cache are computed together (:func:`detection_accuracies`).

    Returns ``(per_image, summary)``: all pairs' per-image rows in one DataFrame (columns
    ``method``, ``detector``) and one summary row per pair, detector by detector.
    """
    prof = prof or config.profile()
    detectors = [_check_detector(d) for d in (detectors or [detector or prof.experiment.detector])]
    methods = list(methods or prof.experiment.detection_methods)
    pairs = [(m, d) for d in detectors for m in methods]
    keys = {p: cache.make_key(("train", "features", "mining", "detection"), method=p[0],
                              folds=folds or prof.experiment.folds, split=split, seed=seed, detector=p[1],
                              data=_dataset_key(ds), profile=config.as_dict(prof)) for p in pairs}
    missing = [p for p in pairs if not cache.entry_path("detection", keys[p], "json").exists()]
    built = detection_accuracies(ds, missing, folds, split, prof, seed, progress) if len(missing) > 1 else {}
    frames, sums = [], []
    for p in pairs:
        build = lambda p=p: built.pop(p, None) or detection_accuracy(ds, p[0], folds, split, prof, seed, progress,
                                                                    detector=p[1])
        per_image, summary = cache.cached("detection", keys[p], "json", build, _save_run, _load_run)
        frames.append(per_image)
        sums.append(summary)
    return pd.concat(frames, ignore_index=True), pd.DataFrame(sums)


def detect_on(train_ds, test_ds, method: str = "sae+bnsae", prof=None, seed: int = 0, progress: bool = True,
              detector: str | None = None):
    """Train ``method`` on every image of ``train_ds``; detect on every image of ``test_ds``."""
    prof = prof or config.profile()
    detector = _check_detector(detector or prof.experiment.detector)
    fs = dataset_features(train_ds, prof.features, progress=progress)
    if detector == "mined":
        ev, _ = search_evaluator_cached(train_ds, sorted({int(i) for i in fs.image_ids}), method, prof, seed,
                                        progress=progress, key={"experiment": "detection", "split": "train-all"})
    else:
        net = NetworkEstimator(method, prof, seed, progress=progress,
                               key={"experiment": "detection", "split": "train-all", "root": str(train_ds.root)})
        ev = Evaluator.from_estimator(net.fit(fs), batch=prof.search.batch)
    rows = []
    recs = [r for r in test_ds.records if r.has_depth and len(r.pos)]
    if progress:
        recs = tqdm(recs, desc=f"detect {method} ({detector})", unit="img")
    for rec in recs:
        det = detect(test_ds.load_rgb(rec), test_ds.load_depth(rec, source=prof.features.depth_source), ev,
                     prof.search, background=test_ds.load_background(rec))
        rows.append({"method": method, "detector": detector, "image_id": rec.image_id,
                     "object_name": rec.object_name, **judge(det, rec.pos), "fold": 0})
    return pd.DataFrame(rows)


def detect_command(train_root, test_root=None, method: str = "sae+bnsae", folds: int | None = None,
                   profile=None, progress: bool = True, detector: str | None = None, split: str = "image") -> dict:
    """``python -m bnsae detect``: top-1 detection accuracy, top-5, the search's ceiling
    (``oracle``), images searched, per-object top-1 IoU; mean and std over folds."""
    prof = config.profile(profile)
    detector = _check_detector(detector or prof.experiment.detector)
    ds = load_dataset(train_root)
    if test_root is not None:
        per_image = detect_on(ds, load_dataset(test_root), method, prof, progress=progress, detector=detector)
        acc, std = float(per_image.correct.mean()), 0.0
        top5, top5_std = float(per_image.top5.mean()), 0.0
        oracle, oracle_std = float(per_image.oracle.mean()), 0.0
        per_fold = [acc]
    else:
        per_image, summary = detection_results(ds, [method], folds, split, prof, progress=progress,
                                               detector=detector)
        sm = summary.iloc[0]
        acc, std = float(sm.accuracy_mean), float(sm.accuracy_std)
        top5, top5_std = float(sm.top5_mean), float(sm.top5_std)
        oracle, oracle_std = float(sm.oracle_mean), float(sm.oracle_std)
        per_fold = [float(v) for v in sm.per_fold]
    per_object = per_image.groupby("object_name").best_iou.mean()
    return {"method": method, "detector": detector, "split": split if test_root is None else "train/test",
            "detection_accuracy": acc, "detection_accuracy_std": std, "per_fold": per_fold,
            "top5_accuracy": top5, "top5_accuracy_std": top5_std, "oracle": oracle, "oracle_std": oracle_std,
            "mean_best_iou": float(per_image.best_iou.mean()),
            "images": int(len(per_image)), "per_object": {str(k): float(v) for k, v in per_object.items()}}
