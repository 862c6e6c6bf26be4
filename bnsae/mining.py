"""An evaluator trained for the search: the labelled rectangles plus mined search windows.

Shao et al. (like Lenz et al.) train the evaluation network on Cornell's
labelled rectangles only, then use it for the exhaustive search of eq. (3),
``G* = argmax_G P(y = 1 | X(G))``. The labelled negatives are hand-drawn near
misses; the search shows the network thousands of windows on the table, on
edges, at sizes and angles no label has. This module trains the *same network
by the same Algorithm 1* on what the search shows it, with hard-negative
mining in rounds as Dalal & Triggs (2005) and Felzenszwalb et al.'s DPM do:

1. **search labels** (:func:`search_labels`): each training image's own
   candidate windows (:func:`bnsae.detection.search_windows`), each labelled
   by the rectangle metric against the image's positives: a window that
   fails it against *every* positive is a negative; a window that passes it
   with IoU above ``MiningConfig.search_positive_iou`` may join the positives.
2. **initial set**: the labelled rectangles; each positive of a searched image
   (``MiningConfig.max_images`` of them, all on the real sample's folds) also in
   ``jitter`` small random perturbations that still pass the metric, the
   best-matching search windows as positives, and ``random_negatives`` random
   failing windows per image.
3. **rounds**: the model scores every training image's candidates (logit
   margin); the ``hard_negatives`` highest-scoring failing windows per image not
   yet in the set are added; Algorithm 1 is run again on the enlarged set,
   with a whitener refitted on it. ``rounds`` times.

Every row of the set, positive or negative, labelled or mined, is also trained on
mirrored left-right, top-bottom and half-turned (``TrainConfig.symmetry_train``: the
half turn is the same rectangle from the opposite corner, a mirror the patch of the
mirror-image scene), by the one mechanism every training path shares
(:func:`bnsae.training.with_symmetries`, inside the :class:`NetworkEstimator` fit).

Only training images are searched: the images of a held-out fold never feed
the mining (the caller passes the training image ids). The whole detector
(whitener, network, what each round added) is cached atomically.
"""
from __future__ import annotations

import dataclasses
import io
import json
import time
from collections import OrderedDict

import numpy as np
import torch
from tqdm.auto import tqdm

from . import cache, config
from .data.cornell import root_fingerprint
from .detection import Evaluator, object_mask, search_windows
from .estimators import NetworkEstimator
from .features import FeatureSet, FeatureWhitener, dataset_features, rectangles_features
from .metrics import paired_rectangle_metric, rectangle_metric
from .models import model_from_payload, model_payload
from .rectangles import rect_params, rects_from_params


@dataclasses.dataclass
class SearchLabels:
    """One training image's search windows with their rectangle-metric labels."""
    image_id: int
    rects: np.ndarray        # (K, 4, 2)
    correct: np.ndarray      # (K,) bool: passes the metric against some positive
    iou: np.ndarray          # (K,) best IoU with a positive


_LABELS: "OrderedDict[tuple, SearchLabels]" = OrderedDict()
_LABELS_MAX = 256       # images kept in memory (~0.5 MB each): shared by the methods of a fold


def search_labels(ds, rec, prof) -> SearchLabels:
    """Step 1: the search's candidates for ``rec`` and their metric labels.

    They depend on the image and the search only, not on any model, so the last
    ``_LABELS_MAX`` images' labels are kept in memory for the next method or round."""
    key = (str(ds.root), int(rec.image_id), prof.search, prof.features.depth_source)
    if key in _LABELS:
        _LABELS.move_to_end(key)
        return _LABELS[key]
    out = _search_labels(ds, rec, prof)
    _LABELS[key] = out
    while len(_LABELS) > _LABELS_MAX:
        _LABELS.popitem(last=False)
    return out


def _search_labels(ds, rec, prof) -> SearchLabels:
    rgb = ds.load_rgb(rec)
    depth = ds.load_depth(rec, source=prof.features.depth_source)
    mask, region = object_mask(rgb, ds.load_background(rec), depth, prof.search)
    cand = search_windows(mask, depth > 0, prof.search, region)
    if len(cand.rects) == 0:
        return SearchLabels(rec.image_id, np.zeros((0, 4, 2)), np.zeros(0, bool), np.zeros(0))
    ok, iou = rectangle_metric(cand.rects, rec.pos)
    return SearchLabels(rec.image_id, cand.rects, np.asarray(ok, bool), np.asarray(iou, float))


def jitter_positives(pos: np.ndarray, copies: int, mcfg, rng: np.random.Generator) -> np.ndarray:
    """``copies`` random small perturbations (centre, angle, size) of each positive
    ``(P, 4, 2)``, kept only where the perturbed rectangle still passes the rectangle
    metric against the positive it came from -> ``(<= P * copies, 4, 2)``."""
    pos = np.asarray(pos, dtype=np.float64).reshape(-1, 4, 2)
    if copies <= 0 or len(pos) == 0:
        return np.zeros((0, 4, 2))
    cx, cy, th, w, h = (np.repeat(v, copies) for v in rect_params(pos))
    n = len(cx)
    u = lambda a: rng.uniform(-a, a, n)
    out = rects_from_params(cx + u(mcfg.jitter_px), cy + u(mcfg.jitter_px), th + np.deg2rad(u(mcfg.jitter_deg)),
                            w * (1 + u(mcfg.jitter_scale)), h * (1 + u(mcfg.jitter_scale)))
    src = np.repeat(np.arange(len(pos)), copies)
    return out[paired_rectangle_metric(out, pos, src)]   # each copy against the positive it came from


def hard_negatives(ev, ds, labels: SearchLabels, k: int, taken: np.ndarray | None = None, prof=None) -> np.ndarray:
    """Step 3 for one image: indices into ``labels.rects`` of the ``k`` windows that fail the
    rectangle metric (and are not ``taken`` yet) with the highest logit margin under ``ev``,
    most confident first."""
    prof = prof or config.profile()
    free = ~labels.correct if taken is None else (~labels.correct & ~taken)
    free = np.flatnonzero(free)
    if len(free) == 0 or k <= 0:
        return free[:0]
    rec = ds.record(labels.image_id)
    m = ev.margin(ds.load_rgb(rec), ds.load_depth(rec, source=prof.features.depth_source), labels.rects[free])
    return free[np.argsort(-m, kind="stable")[:k]]


def _training_rows(fs: FeatureSet, train_ids) -> np.ndarray:
    return np.flatnonzero(np.isin(fs.image_ids, np.asarray(list(train_ids), dtype=np.int64)))


class _Pool:
    """The growing training set: feature rows, labels, image ids and what each came from."""

    def __init__(self):
        self.x, self.m, self.y, self.img, self.src = [], [], [], [], []

    def add(self, x, m, y, img, src: str):
        if len(x):
            self.x.append(np.asarray(x, np.float32))
            self.m.append(np.asarray(m, np.float32))
            self.y.append(np.broadcast_to(np.asarray(y, np.int64), (len(x),)).copy())
            self.img.append(np.broadcast_to(np.asarray(img, np.int64), (len(x),)).copy())
            self.src += [src] * len(x)

    def featureset(self) -> FeatureSet:
        n = len(self.src)
        return FeatureSet(x=np.concatenate(self.x), mask=np.concatenate(self.m), y=np.concatenate(self.y),
                          image_ids=np.concatenate(self.img), object_ids=np.full(n, -1, np.int64),
                          rect_index=np.full(n, -1, np.int64), rects=np.zeros((n, 4, 2), np.float32))

    def counts(self) -> dict:
        src = np.array(self.src)
        return {s: int((src == s).sum()) for s in dict.fromkeys(self.src)}


def _add_windows(pool: _Pool, ds, picks: dict, y: int, src: str, fcfg, device):
    """Features of the windows ``picks`` (image id -> (K, 4, 2)) into ``pool`` with label ``y``."""
    picks = {i: r for i, r in picks.items() if len(r)}
    if not picks:
        return
    x, m = rectangles_features(ds, picks, fcfg, device)
    img = np.concatenate([np.full(len(r), i) for i, r in picks.items()])
    pool.add(x, m, y, img, src)


def _train(method, pool: _Pool, prof, seed, device, key):
    """Algorithm 1 on the pool (whitener refitted on it): ``(evaluator, training seconds)``."""
    net = NetworkEstimator(method, prof, seed, device=device, key=key).fit(pool.featureset())
    return Evaluator.from_estimator(net, batch=prof.search.batch), net.train_seconds_


def train_search_evaluator(ds, train_ids, method: str = "sae+bnsae", prof=None, seed: int = 0, device=None,
                           progress: bool = False, key=None) -> tuple[Evaluator, dict]:
    """Steps 1-3 on the training images ``train_ids`` of ``ds``: ``(evaluator, stats)``.

    ``stats``: rows added per source (``labelled``, ``jitter``,
    ``search-positive``, ``random-negative``, ``hard-negative-r``; each trained on
    with its symmetric copies where ``TrainConfig.symmetry_train``), the images
    mined, the training and mining seconds of each round.
    """
    prof = prof or config.profile()
    mcfg = prof.mining
    rng = np.random.default_rng([seed, 8])
    fs = dataset_features(ds, prof.features, device=device, progress=False)
    rows = _training_rows(fs, train_ids)
    lab = fs.subset(rows)
    pool = _Pool()
    pool.add(lab.x, lab.mask, lab.y, lab.image_ids, "labelled")

    ids = sorted({int(i) for i in lab.image_ids})
    ids = [i for i in ids if len(ds.record(i).pos)]
    lab_ids = list(ids)
    if mcfg.max_images is not None and len(ids) > mcfg.max_images:
        ids = sorted(rng.choice(ids, mcfg.max_images, replace=False).tolist())
    # every augmentation drawn here (jitter, search windows) comes from the searched images only,
    # so that a cap on them bounds the training set
    t0 = time.perf_counter()
    it = ids
    if progress:
        it = tqdm(ids, desc=f"mining: search labels ({method})", unit="img", leave=False)
    labels = {i: search_labels(ds, ds.record(i), prof) for i in it}
    jit, spos, rneg = {}, {}, {}
    taken = {i: np.zeros(len(labels[i].rects), bool) for i in ids}
    for i in ids:
        L = labels[i]
        jit[i] = jitter_positives(ds.record(i).pos, mcfg.jitter, mcfg, rng)
        good = np.flatnonzero(L.correct & (L.iou > mcfg.search_positive_iou))
        good = good[np.argsort(-L.iou[good], kind="stable")][:mcfg.search_positives]
        spos[i] = L.rects[good]
        bad = np.flatnonzero(~L.correct)
        pick = rng.choice(bad, min(mcfg.random_negatives, len(bad)), replace=False) if len(bad) else bad
        taken[i][pick] = True
        rneg[i] = L.rects[pick]
    _add_windows(pool, ds, jit, 1, "jitter", prof.features, device)
    _add_windows(pool, ds, spos, 1, "search-positive", prof.features, device)
    _add_windows(pool, ds, rneg, 0, "random-negative", prof.features, device)
    mine_s = [time.perf_counter() - t0]
    mkey = dataclasses.asdict(mcfg)
    if mcfg.max_images is not None and mcfg.max_images >= len(lab_ids):
        mkey["max_images"] = None
    base_key = cache.make_key("mining", mining=mkey, extra=key)
    ev, train_s = _train(method, pool, prof, seed, device, {**base_key, "round": 0})
    train_s = [train_s]
    for r in range(1, mcfg.rounds + 1):
        t = time.perf_counter()
        hard = {}
        it = ids
        if progress:
            it = tqdm(ids, desc=f"mining: round {r} ({method})", unit="img", leave=False)
        for i in it:
            pick = hard_negatives(ev, ds, labels[i], mcfg.hard_negatives, taken[i], prof)
            taken[i][pick] = True
            hard[i] = labels[i].rects[pick]
        _add_windows(pool, ds, hard, 0, f"hard-negative-{r}", prof.features, device)
        mine_s.append(time.perf_counter() - t)
        ev, s = _train(method, pool, prof, seed, device, {**base_key, "round": r})
        train_s.append(s)
    stats = {"rows": pool.counts(), "images_mined": len(ids), "train_seconds": train_s,
             "mining_seconds": mine_s, "n_train": int(sum(pool.counts().values()))}
    return ev, stats


# --------------------------------------------------------------------------- cache
def _save(obj, path) -> None:
    ev, stats = obj
    payload = {"model": model_payload(ev.model), "whitener": {k: torch.as_tensor(np.asarray(v))
                                                              for k, v in ev.whitener.state_dict().items()},
               "stats": json.dumps(stats)}
    with open(path, "wb") as fh:
        torch.save(payload, fh)


def _loader(prof, device):
    def load(path):
        with open(path, "rb") as fh:
            payload = torch.load(io.BytesIO(fh.read()), map_location="cpu", weights_only=True)
        w = FeatureWhitener.from_state_dict({k: v.numpy() for k, v in payload["whitener"].items()})
        ev = Evaluator(w, model_from_payload(payload["model"]), prof.features, device=device,
                       batch=prof.search.batch)
        return ev, json.loads(payload["stats"])
    return load


def search_evaluator_cached(ds, train_ids, method: str = "sae+bnsae", prof=None, seed: int = 0, device=None,
                            progress: bool = False, key=None) -> tuple[Evaluator, dict]:
    """:func:`train_search_evaluator` through the atomic cache (kind ``detectors``), keyed by
    the data, the training image ids, the method, seed, profile and code versions."""
    prof = prof or config.profile()
    # only what changes the detector: not how the search ranks (smooth), its batch, the cascade,
    # the experiment settings or the synthetic twin's
    full_prof = config.as_dict(prof)
    pd_ = {k: full_prof[k] for k in ("features", "sae", "bnsae", "plain_sae", "train", "search", "mining")}
    for k in ("smooth", "rerank_top", "batch", "cascade_hidden", "cascade_keep"):
        pd_["search"].pop(k, None)
    if pd_["mining"]["max_images"] is not None and pd_["mining"]["max_images"] >= len(train_ids):
        pd_["mining"]["max_images"] = None     # a cap above the image count changes nothing
    full = cache.make_key(("mining", "train", "features"), root=str(ds.root), fingerprint=root_fingerprint(ds.root),
                          train_ids=sorted(int(i) for i in train_ids), method=method, seed=seed,
                          profile=pd_, extra=key)
    return cache.cached("detectors", full, "pt",
                        lambda: train_search_evaluator(ds, train_ids, method, prof, seed, device, progress, key),
                        _save, _loader(prof, device))
