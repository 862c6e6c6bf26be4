"""Detection experiments: cross-validated detection accuracy, Tables II and IV.

Protocol (Lenz et al.; METHOD.md s.1, s.8): k-fold cross-validation over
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

import time

import numpy as np
import pandas as pd

from .. import config
from ..data.splits import kfold_indices
from ..detection import Evaluator, detect
from ..features import dataset_features, prepare_inputs
from ..metrics import rectangle_metric
from ..training import train_cached

# Shao et al., Table II (%): two-layer SAE / SAE + BN-SAE
PAPER_TABLE_II = {
    "Banana": {"sae-reg": 31.24, "sae+bnsae": 49.07},
    "Shovel": {"sae-reg": 26.88, "sae+bnsae": 58.46},
    "Shoe": {"sae-reg": 12.89, "sae+bnsae": 50.52},
    "Brush": {"sae-reg": 25.42, "sae+bnsae": 33.81},
    "Bottle": {"sae-reg": 48.32, "sae+bnsae": 63.72},
    "Bulb": {"sae-reg": 51.78, "sae+bnsae": 53.65},
}
# Shao et al., Table IV (%): two BN-SAE layers / SAE + BN-SAE
PAPER_TABLE_IV = {
    "Banana": {"bnsae+bnsae": 19.43, "sae+bnsae": 49.07},
    "Shovel": {"bnsae+bnsae": 0.0, "sae+bnsae": 58.46},
    "Shoe": {"bnsae+bnsae": 18.89, "sae+bnsae": 50.52},
}
PAPER_TABLES = {"II": PAPER_TABLE_II, "IV": PAPER_TABLE_IV}

# paper's object -> Cornell z.txt names averaged for it. "Shovel" is not a Cornell
# name; Spatula is this project's guess (a flat scoop on a handle) and is labelled as such.
PAPER_OBJECT_NAMES = {
    "Banana": ("Banana",),
    "Shovel": ("Spatula",),
    "Shoe": ("Shoe",),
    "Brush": ("Brush", "Hair_Brush"),
    "Bottle": ("Paint_Bottle", "Spices_Bottle"),
    "Bulb": ("Light_Bulb",),
}


def _image_folds(ds, image_ids: np.ndarray, folds: int, split: str, seed: int):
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


def detection_accuracy(ds, method: str = "sae+bnsae", folds: int | None = None, split: str = "image",
                       prof=None, seed: int = 0, progress: bool = False, device=None):
    """Cross-validated detection (METHOD.md s.8) of network variant ``method``.

    Returns ``(per_image, summary)``: ``per_image`` a DataFrame with one row per
    held-out image (``image_id, object_id, object_name, fold, correct,
    best_iou, score, n_candidates, seconds, top``; ``top`` the (4, 2) detected
    rectangle as nested lists, None without candidates); ``summary`` a dict
    with ``accuracy_mean``, ``accuracy_std`` (over folds), ``per_fold``
    accuracies, ``mean_best_iou`` and the protocol. Images without depth or
    without positive rectangles are not searched (``summary['skipped']``).
    """
    prof = prof or config.profile()
    folds = int(folds or prof.experiment.folds)
    fs = dataset_features(ds, prof.features, device=device, progress=progress)
    usable = sorted({int(i) for i in fs.image_ids})
    usable = np.array([i for i in usable if len(ds.record(i).pos)], dtype=np.int64)
    fold_of_image = _image_folds(ds, usable, folds, split, seed)
    fold_of = dict(zip(usable.tolist(), fold_of_image.tolist()))
    row_fold = np.array([fold_of.get(int(i), -1) for i in fs.image_ids])

    rows = []
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(usable), desc=f"detect {method} ({split}-wise)", unit="img")
    for f in range(folds):
        train_rows = np.flatnonzero((row_fold != f) & (row_fold >= 0))
        train = fs.subset(train_rows)
        x_tr, m_tr, _, _, whitener = prepare_inputs(train, None, prof.features)
        res = train_cached(method, x_tr, m_tr, train.y, prof=prof, seed=seed, device=device, progress=False,
                           key={"experiment": "detection", "split": split, "folds": folds, "fold": f})
        ev = Evaluator(whitener, res.model, prof.features, device=device, batch=prof.search.batch)
        for iid in usable[fold_of_image == f]:
            rec = ds.record(int(iid))
            rgb, depth = ds.load_rgb(rec), ds.load_depth(rec, source=prof.features.depth_source)
            t = time.perf_counter()
            det = detect(rgb, depth, ev, prof.search, background=ds.load_background(rec))
            secs = time.perf_counter() - t
            if det.top is None:
                ok, iou = False, 0.0
            else:
                ok, iou = rectangle_metric(det.top, rec.pos)
            rows.append({"image_id": int(iid), "object_id": rec.object_id, "object_name": rec.object_name,
                         "fold": f, "correct": bool(ok), "best_iou": float(iou),
                         "score": float(det.scores[0]) if len(det.scores) else np.nan,
                         "n_candidates": det.n_candidates, "seconds": secs,
                         "top": None if det.top is None else det.top.tolist()})
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    per_image = pd.DataFrame(rows)
    per_image.insert(0, "method", method)
    acc = per_image.groupby("fold")["correct"].mean()
    summary = {"method": method, "split": split, "folds": folds, "seed": seed, "profile": prof.name,
               "images": len(per_image), "skipped": len(ds.records) - len(usable),
               "accuracy_mean": float(acc.mean()), "accuracy_std": float(acc.std(ddof=0)),
               "per_fold": acc.tolist(), "mean_best_iou": float(per_image["best_iou"].mean()),
               "lenz_recalled": {"image": 0.739, "object": 0.756}[split]}
    return per_image, summary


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
