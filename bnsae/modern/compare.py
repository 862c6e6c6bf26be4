"""BN-SAE beside GR-ConvNet and GG-CNN: one table on the same images, folds and metric, and
the learning curve (issue 42, items 3-5).

Every method is run by its own cached experiment and reported in the same shape:

* GR-ConvNet and GG-CNN by :func:`bnsae.modern.evaluate.modern_detection`, per crop protocol
  (``"object"``: background subtraction, no ground truth at test time; ``"gt"``: the release's
  crop on the ground truth);
* the BN-SAE variants (``sae+bnsae``, ``sae-reg``, any :func:`bnsae.models.parse_method` name) by
  Lenz's search with the evaluator trained for it (:mod:`bnsae.mining`): on all of a fold's
  training images through :func:`bnsae.experiments.detection.detection_results`, on a subset
  (the learning curve) through :func:`bnsae.mining.search_evaluator_cached` on the same subset
  the modern networks get (:func:`bnsae.modern.evaluate.training_subset`).

Folds come from one function for all (:func:`bnsae.experiments.detection.fold_setup` /
:func:`bnsae.modern.evaluate.fold_of_images`), each image is judged by
:func:`bnsae.metrics.rectangle_metric`; top-1, top-5 and the ceiling (some grasp kept is
correct) are means over folds with their standard deviation. Seconds per image are divided
by nothing here: :func:`comparison_facts` stores the run's measured matmul peak beside them,
so that the report gives each as seconds and as seconds at a reference peak.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from .. import config
from ..detection import detect
from ..experiments.detection import detection_results, fold_setup, judge as search_judge
from ..experiments.noise_floor import paired_difference
from ..mining import search_evaluator_cached
from ..timing import matmul_peak_gflops
from .evaluate import detect_grasps, modern_detection, run_folds, training_subset
from .nets import METHODS, build_net
from .pipeline import prepare_image
from .settings import modern_config

# Published full-Cornell figures (885 images), the reference column (docs/modern.md):
# (GR-ConvNet: Kumra et al., IROS 2020) and bnsae.paper (Lenz et al., recalled). GG-CNN's papers
# give no Cornell figure on this metric: None.
PUBLISHED = {"grconvnet": {"image": 0.977, "object": 0.966, "source": "Kumra et al., IROS 2020"},
             "ggcnn": {"image": None, "object": None, "source": "Morrison et al., RSS 2018 (none on this metric)"}}


def is_modern(method: str) -> bool:
    return method in METHODS


def bnsae_subset_detection(ds, method: str, train_images: int | None, folds: int, split: str, prof=None,
                           seed: int = 0, progress: bool = False, fold_ids=None):
    """BN-SAE detection with each fold's evaluator trained on ``train_images`` of its training
    images (:func:`training_subset`; None: all), on the folds ``fold_ids`` of ``folds`` (None:
    all), held-out images chosen and searched as
    :func:`bnsae.experiments.detection.detection_accuracy` does (at most the profile's
    ``detection_images_per_fold``; on all training images its cache entry is theirs).
    ``(per_image, summary)``."""
    prof = config.profile(prof)
    _, usable, fold, _ = fold_setup(ds, folds, split, prof, seed)
    rows, n = [], []
    for f in run_folds(folds, fold_ids):
        subset = training_subset(usable[fold != f], train_images, seed, f)
        n.append(len(subset))
        key = {"experiment": "detection", "split": split, "folds": folds, "fold": f}   # detection_results' entry
        if train_images is not None and len(subset) < int((fold != f).sum()):
            key = {**key, "experiment": "modern-curve", "train_images": len(subset)}
        ev, _ = search_evaluator_cached(ds, subset, method, prof, seed, None, progress, key)
        held_out, cap = usable[fold == f], prof.experiment.detection_images_per_fold
        if cap is not None and len(held_out) > cap:       # the cap and choice of detection_accuracy
            held_out = np.sort(np.random.default_rng([seed, f]).choice(held_out, cap, replace=False))
        for iid in tqdm(held_out, desc=f"detect {method} fold {f + 1}/{folds}", unit="img", disable=not progress):
            rec = ds.record(int(iid))
            rgb, depth = ds.load_rgb(rec), ds.load_depth(rec, source=prof.features.depth_source)
            t = time.perf_counter()
            det = detect(rgb, depth, ev, prof.search, background=ds.load_background(rec))
            rows.append({"method": method, "image_id": int(iid), "fold": f, **search_judge(det, rec.pos),
                         "seconds": time.perf_counter() - t})
    per_image = pd.DataFrame(rows)
    return per_image, {**fold_summary(per_image), "trained_images_per_fold": float(np.mean(n))}


def fold_summary(per_image: pd.DataFrame) -> dict:
    """Top-1, top-5 and ceiling as mean and std over folds, and the mean seconds per image."""
    by = per_image.groupby("fold")
    out = {"folds": int(per_image["fold"].nunique()), "images": int(len(per_image)),
           "seconds_per_image": float(per_image["seconds"].mean())}
    for name, col in (("accuracy", "correct"), ("top5", "top5"), ("oracle", "oracle")):
        acc = by[col].mean()
        out[f"{name}_mean"], out[f"{name}_std"] = float(acc.mean()), float(acc.std(ddof=0))
    out["per_fold"] = by["correct"].mean().tolist()
    return out


def method_detection(ds, method: str, crop: str = "object", folds: int | None = None, split: str = "object",
                     prof=None, seed: int = 0, train_images: int | None = None, progress: bool = False,
                     cfg=None, fold_ids=None) -> dict:
    """One row of the comparison: ``method`` detected over ``folds`` ``split``-wise folds (all
    cached). ``crop`` is the modern networks' crop protocol; BN-SAE's search has its own
    region (the object mask), reported as ``"search"``. ``train_images``: the learning curve's
    subset size per fold (None: all training images); ``fold_ids``: only these folds of
    ``folds`` (the assignment stays that of ``folds``; None: all)."""
    prof = config.profile(prof)
    folds = int(folds or prof.experiment.folds)
    if is_modern(method):
        per_image, s = modern_detection(ds, method, folds, split, crop, prof, seed, progress, cfg=cfg,
                                        train_images=train_images, fold_ids=fold_ids)
        extra = {"crop": crop, "train_crops": s["train_crops"], "release_ratio": s["release_ratio"],
                 "train_seconds": s["train_seconds"], "val_curve": s["val_curve"],
                 "trained_images_per_fold": s["trained_images_per_fold"]}
    elif train_images is None and fold_ids is None:
        per_image, summary = detection_results(ds, [method], folds, split, prof, seed, progress, detector="mined")
        extra = {"crop": "search", "trained_images_per_fold": float(summary.iloc[0]["train_images_per_fold"])}
    else:
        per_image, s = bnsae_subset_detection(ds, method, train_images, folds, split, prof, seed, progress, fold_ids)
        extra = {"crop": "search", "trained_images_per_fold": s["trained_images_per_fold"]}
    cells = per_image[["image_id", "fold", "correct", "top5", "oracle"]].astype(int).to_dict("records")
    return {"method": method, "split": split, "of_folds": folds, "train_images_asked": train_images,
            **fold_summary(per_image),
            "fold_ids": sorted(int(f) for f in per_image["fold"].unique()), **extra, "per_image": cells}


def paired_gap(rows, a: dict | str, b: dict | str, metric: str = "correct", n_boot: int = 2000, seed: int = 0) -> dict:
    """``a`` minus ``b`` (points of top-1 for ``metric="correct"``, or ``"top5"``) on the images
    both were tested on, with the paired bootstrap interval over images
    (:func:`bnsae.experiments.noise_floor.paired_difference`) and its :func:`reading`.
    ``a``, ``b``: rows of :func:`method_detection`, or labels ``"method/crop"`` found in ``rows``."""
    a, b = (_find(rows, x) if isinstance(x, str) else x for x in (a, b))
    la, lb = label(a), label(b)
    frames = [pd.DataFrame(r["per_image"]).assign(method=lab, repeat=0, n=1) for r, lab in ((a, la), (b, lb))]
    d = paired_difference(pd.concat(frames, ignore_index=True), la, lb, metric, n_boot, seed)
    return {**d, "verdict": reading(d)}


def reading(gap: dict) -> str:
    """The words for a paired gap: ``"a above b"`` when its 95% interval lies above zero,
    ``"b above a"`` when below, else ``"inside the noise"``."""
    if gap["low"] > 0:
        return "a above b"
    if gap["high"] < 0:
        return "b above a"
    return "inside the noise"


def label(row: dict) -> str:
    """``method/crop`` (crop ``search`` for BN-SAE), with ``@N`` for a learning-curve row and
    `` (E epochs)`` for a budget check's row (``epochs_asked``)."""
    n, e = row.get("train_images_asked"), row.get("epochs_asked")
    return f"{row['method']}/{row['crop']}" + (f"@{n}" if n else "") + (f" ({e} epochs)" if e else "")


FLAT_BLOCK = 10      # epochs a block: the last block's mean validation loss against the block before


def curve_flatness(curve, block: int = FLAT_BLOCK) -> float:
    """How much a validation curve still falls at its end: the mean validation loss of its last
    ``block`` epochs relative to that of the ``block`` before, in percent (negative: still
    falling; NaN when the curve has fewer than ``2 * block`` epochs). ``curve``: one fold's
    rows of ``val_curve`` (dicts with ``val_loss``)."""
    v = np.array([h["val_loss"] for h in curve], dtype=float)
    if len(v) < 2 * block:
        return float("nan")
    last, before = v[-block:].mean(), v[-2 * block:-block].mean()
    return float(100.0 * (last - before) / before)


def budget_check(rows) -> list:
    """Each row trained for ``epochs_asked`` epochs (a budget check's row, shorter or longer
    than the budget) beside its budget twin (same method, crop, split and training images, at
    the budget's epochs), on the folds both ran: ``short`` and ``long`` (each ``epochs``,
    ``top1`` and ``top1_std`` over those folds, the per-fold :func:`curve_flatness` ``flatness``, ``train_crops``,
    ``release_ratio`` and ``budget``, whether it is the budget's row), the paired top-1 gap
    ``gap`` (long minus short) and the long row's gap to ``sae+bnsae`` (``gap_to_bnsae``, None
    without its row). Where the gap lies above zero the shorter training is too short; inside
    the noise, the end of the long row's curves says whether training still improved. A row at
    the budget's own epochs is not a check and is left out."""
    rows = list(rows)
    out = []
    for r in (r for r in rows if r.get("epochs_asked")):
        base = [b for b in rows if not b.get("epochs_asked") and b["method"] == r["method"]
                and b["crop"] == r["crop"] and b["split"] == r["split"]
                and b["train_images_asked"] == r["train_images_asked"]]
        if not base:
            continue
        b = base[0]
        if len(r["val_curve"][0]) == len(b["val_curve"][0]):     # the budget's own epochs: nothing to check
            continue
        long_row, short_row = (r, b) if len(r["val_curve"][0]) > len(b["val_curve"][0]) else (b, r)
        folds, same = _on_shared_folds(long_row, short_row)
        out.append({"label": label(b), "folds": sorted(folds), "short": _check_side(short_row, folds, b),
                    "long": _check_side(long_row, folds, b), "gap": paired_gap(same, same[0], same[1]),
                    "gap_to_bnsae": _gap_to_bnsae(rows, long_row)})
    return out


def _check_side(x: dict, folds, budget_row: dict) -> dict:
    """One side of a budget check: ``x``'s epochs, top-1 (mean and spread over ``folds``), the
    flatness of its curves on those folds, its crops, and whether it is the budget's row."""
    acc = np.array([a for f, a in zip(x["fold_ids"], x["per_fold"]) if f in folds], float)
    return {"epochs": len(x["val_curve"][0]), "top1": float(acc.mean()), "top1_std": float(acc.std()),
            "flatness": [curve_flatness(c) for f, c in zip(x["fold_ids"], x["val_curve"]) if f in folds],
            "train_crops": x.get("train_crops"), "release_ratio": x.get("release_ratio"), "budget": x is budget_row}


def _gap_to_bnsae(rows, r: dict) -> dict | None:
    """``r`` minus ``sae+bnsae``'s row at the same training images, on the images both ran."""
    ref = [b for b in rows if b["method"] == "sae+bnsae" and b["train_images_asked"] == r["train_images_asked"]
           and b["split"] == r["split"] and not b.get("epochs_asked")]
    if not ref:
        return None
    _, same = _on_shared_folds(r, ref[0])
    return paired_gap(same, same[0], same[1])


def _on_shared_folds(a: dict, b: dict):
    """``(folds, [a, b])``: the folds both rows ran, and both rows' per-image cells on them only."""
    folds = set(a["fold_ids"]) & set(b["fold_ids"])
    return folds, [{**x, "per_image": [c for c in x["per_image"] if c["fold"] in folds]} for x in (a, b)]


def _find(rows, name: str) -> dict:
    hits = [r for r in rows if label(r) == name]
    if len(hits) != 1:
        raise ValueError(f"{len(hits)} comparison rows are labelled {name!r}; labels: {[label(r) for r in rows]}")
    return hits[0]


def comparison_table(rows) -> pd.DataFrame:
    """The side-by-side table (percent, mean ± std over folds) of :func:`method_detection` rows,
    with the published full-data figure of each method as the reference column."""
    out = []
    for r in rows:
        pub = PUBLISHED.get(r["method"], {}).get(r["split"])
        out.append({"method": r["method"], "crop": r["crop"], "split": r["split"],
                    "folds": f"{r['folds']} of {r.get('of_folds', r['folds'])}",
                    "train images / fold": round(r["trained_images_per_fold"], 1),
                    "top-1 %": f"{100 * r['accuracy_mean']:.1f} ± {100 * r['accuracy_std']:.1f}",
                    "top-5 %": f"{100 * r['top5_mean']:.1f} ± {100 * r['top5_std']:.1f}",
                    "ceiling %": f"{100 * r['oracle_mean']:.1f} ± {100 * r['oracle_std']:.1f}",
                    "s / image": round(r["seconds_per_image"], 3),
                    "published (885 images) %": "" if pub is None else f"{100 * pub:.1f}"})
    return pd.DataFrame(out)


def learning_curve(ds, methods, sizes, folds: int | None = None, split: str = "object", crop: str = "object",
                   prof=None, seed: int = 0, progress: bool = False, cfg=None, fold_ids=None) -> pd.DataFrame:
    """Top-1 against the number of training images per fold: for each size, every method is
    trained on the same :func:`training_subset` of each fold and tested on the fold's held-out
    images. One row per (method, size): ``method, train_images, top1, top1_std, top5, folds``."""
    rows = []
    for n in sizes:
        for m in methods:
            r = method_detection(ds, m, crop, folds, split, prof, seed, int(n), progress, cfg, fold_ids)
            rows.append({"method": m, "train_images": r["trained_images_per_fold"], "top1": r["accuracy_mean"],
                         "top1_std": r["accuracy_std"], "top5": r["top5_mean"], "folds": r["folds"]})
    return pd.DataFrame(rows)


def turn_sentence(gaps: list, a: str = "grconvnet", b: str = "sae+bnsae") -> str:
    """Where ``a`` overtakes ``b`` on the learning curve, in words computed from the paired gaps
    (one per size, :func:`paired_gap` of ``a`` minus ``b`` with ``train_images``)."""
    if not gaps:
        return "The learning curve was not computed."
    sizes = ", ".join(f"{g['train_images']:g}" for g in gaps)
    ahead = [g["train_images"] for g in gaps if g["low"] > 0]
    behind = [g["train_images"] for g in gaps if g["high"] < 0]
    if len(ahead) == len(gaps):
        return f"{a} is ahead of {b} at every size measured ({sizes} training images a fold)."
    if len(behind) == len(gaps):
        return f"{b} is ahead of {a} at every size measured ({sizes} training images a fold)."
    if ahead:
        return (f"{a} is ahead of {b} at {', '.join(f'{n:g}' for n in ahead)} training images a fold (95% paired "
                f"interval above zero); at the other sizes of {sizes} the gap is inside the noise or reversed.")
    lead = f"; {b} leads at {', '.join(f'{n:g}' for n in behind)}" if behind else ""
    return f"{a} is not ahead of {b} outside the noise at any size measured ({sizes} training images a fold){lead}."


def comparison_facts(rows, curve_rows=(), peak=None, data: str = "", budget: str = "") -> dict:
    """What REPORT.md's section needs (:func:`bnsae.modern.report.report_section`): the table's
    rows (per-image cells dropped), the paired top-1 gaps of each network and crop against
    ``sae+bnsae``, the learning curve with its gaps and the sentence on where it turns, the
    matmul peak of the run (``{"start", "end"}`` GFLOP/s) and the published figures."""
    rows, curve_rows = list(rows), list(curve_rows)
    base = [r for r in rows if r["method"] == "sae+bnsae"]
    gaps = [paired_gap(rows, r, base[0]) for r in rows if is_modern(r["method"])] if base else []
    curve_gaps = []
    for n in sorted({r["train_images_asked"] for r in curve_rows}, key=lambda n: np.inf if n is None else n):
        at = {r["method"]: r for r in curve_rows if r["train_images_asked"] == n}
        if "grconvnet" in at and "sae+bnsae" in at:
            g = paired_gap(curve_rows, at["grconvnet"], at["sae+bnsae"])
            curve_gaps.append({**g, "train_images": at["grconvnet"]["trained_images_per_fold"]})
    strip = [{k: v for k, v in r.items() if k != "per_image"} for r in rows + curve_rows]
    return {"data": data, "budget": budget, "rows": strip[:len(rows)], "curve_rows": strip[len(rows):],
            "gaps": gaps, "curve_gaps": curve_gaps, "turn": turn_sentence(curve_gaps),
            "matmul_peak_gflops": peak, "published": PUBLISHED}


BENCHMARK = Path(__file__).resolve().parents[2] / "benchmarks" / "modern.json"


def load_benchmark(path=None) -> dict | None:
    """The committed results of ``benchmarks/modern.py`` (the full budget on every fold of the
    real sample), or None when the file is not at hand (an installed package without the
    checkout's ``benchmarks/``)."""
    path = Path(path) if path is not None else BENCHMARK
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e}); rerun benchmarks/modern.py") from e


def benchmark_facts(stored: dict, split: str = "object", folds: int = 5, curve: str = "grconvnet") -> dict:
    """:func:`comparison_facts` of the rows ``benchmarks/modern.py`` stored (``stored``: its
    JSON) for ``split``-wise ``folds`` folds: the table's rows trained on all training images,
    the learning curve of ``curve`` and ``sae+bnsae`` (their rows at ``N`` images plus those at
    all), with each row's command and seconds, the file's ``speed`` entry (one run timing
    every method) as ``speed``, and the :func:`budget_check` of the rows trained for other
    epochs than the budget's (``@EPOCHS`` steps, kept out of the table and the curve)."""
    order = {m: i for i, m in enumerate(("sae+bnsae", "sae-reg", *METHODS))}
    every = sorted((r for r in stored.get("rows", {}).values() if r["split"] == split and r["of_folds"] == folds),
                   key=lambda r: (order.get(r["method"], len(order)), r["crop"] == "gt", r["train_images_asked"] or 0))
    rows = [r for r in every if not r.get("epochs_asked")]
    full = [r for r in rows if r["train_images_asked"] is None]
    curve_rows = [r for r in rows if r["train_images_asked"] is not None]
    curve_rows += [r for r in full if r["method"] in (curve, "sae+bnsae") and r["crop"] in ("object", "search")]
    peaks = [v for r in rows for v in (r.get("matmul_peak_gflops") or {}).values() if v]
    data = (f"the real Cornell images at `{Path(stored.get('root', '')).name}/` ({max(r['images'] for r in full)} images), "
            f"{split}-wise {folds} folds" if full else "")
    facts = comparison_facts(full, curve_rows, {"start": min(peaks), "end": max(peaks)} if peaks else None,
                             data=data, budget=_budget_words(full))
    facts["speed"] = stored.get("speed")
    facts["budget_check"] = budget_check(every)
    facts["commands"] = sorted({r["command"] for r in every if r.get("command")})
    return facts


def _budget_words(rows) -> str:
    seen = {r["method"]: r for r in rows if is_modern(r["method"])}
    return ", ".join(f"{m} {r['train_crops']:,} crops a fold (the release's / {r['release_ratio']:.0f})"
                     for m, r in sorted(seen.items()))


def speed(ds, methods, image_ids, prof=None, seed: int = 0, folds: int = 5, split: str = "object",
          repeats: int = 3, crop: str = "object", cfg=None) -> dict:
    """Seconds per image of each method measured in one run, alternately on the same images
    (each image's fastest of ``repeats``, the median over images: on a shared machine the least
    disturbed run), with the float32 matmul peak measured before and after
    (:func:`bnsae.timing.matmul_peak_gflops`). A network's speed does not depend on its
    weights: GR-ConvNet and GG-CNN run freshly initialised; BN-SAE's search runs the evaluator
    trained for it on fold 0 (:func:`bnsae.mining.search_evaluator_cached`, trained if missing).
    Both count reading the image's files; then the networks' finding the object
    (``crop="object"``), filling depth holes, the crop, the forward pass and the decoding; the
    search's its object mask, candidates and scoring."""
    prof = config.profile(prof)
    cfg = cfg or modern_config(prof)
    _, usable, fold, _ = fold_setup(ds, folds, split, prof, seed)
    runners = {}
    for m in methods:
        if is_modern(m):
            torch.manual_seed(seed)
            net = build_net(m).to(config.device()).eval()
            runners[m] = lambda rec, net=net, m=m: detect_grasps(
                net, m, prepare_image(ds, rec, prof.search, prof.features.depth_source), cfg, crop)
        else:
            ev, _ = search_evaluator_cached(ds, usable[fold != 0], m, prof, seed, None, False,
                                            {"experiment": "detection", "split": split, "folds": folds, "fold": 0})
            runners[m] = lambda rec, ev=ev: detect(ds.load_rgb(rec), ds.load_depth(rec, source=prof.features.depth_source),
                                                   ev, prof.search, background=ds.load_background(rec))
    peak_start = matmul_peak_gflops()
    best = {m: [] for m in methods}
    for iid in image_ids:
        rec = ds.record(int(iid))
        times = {m: [] for m in methods}
        for _ in range(repeats):
            for m in methods:
                t = time.perf_counter()
                runners[m](rec)
                times[m].append(time.perf_counter() - t)
        for m in methods:
            best[m].append(min(times[m]))
    return {"seconds_per_image": {m: float(np.median(v)) for m, v in best.items()}, "images": len(image_ids),
            "repeats": repeats, "matmul_peak_gflops": {"start": peak_start, "end": matmul_peak_gflops()},
            "threads": torch.get_num_threads(), "device": str(config.device())}
