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
the mining (the caller passes the training image ids). Several methods' evaluators of
one fold are trained together (:func:`train_search_evaluators`): the search labels, the
initial windows' features and each round's window features are computed once for all of them. The whole detector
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
from .detection import Evaluator, object_mask, search_windows, shared_margins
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
    taken = np.zeros(len(labels.rects), bool) if taken is None else taken
    return hard_negatives_all([ev], ds, labels, k, [taken], prof or config.profile())[0]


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


def _train(method, pool: _Pool, prof, seed, device, key, progress: bool = False):
    """Algorithm 1 on the pool (whitener refitted on it): ``(evaluator, training seconds)``; ``progress``:
    Algorithm 1's stage bars."""
    net = NetworkEstimator(method, prof, seed, device=device, key=key, progress=progress).fit(pool.featureset())
    return Evaluator.from_estimator(net, batch=prof.search.batch), net.train_seconds_


def train_search_evaluator(ds, train_ids, method: str = "sae+bnsae", prof=None, seed: int = 0, device=None,
                           progress: bool = False, key=None) -> tuple[Evaluator, dict]:
    """Steps 1-3 on the training images ``train_ids`` of ``ds``: ``(evaluator, stats)``.

    ``stats``: rows added per source (``labelled``, ``jitter``,
    ``search-positive``, ``random-negative``, ``hard-negative-r``; each trained on
    with its symmetric copies where ``TrainConfig.symmetry_train``), the images
    mined, the training and mining seconds of each round.
    """
    return train_search_evaluators(ds, train_ids, [method], prof, seed, device, progress, key)[0]


def _initial_windows(ds, labels: dict, ids, mcfg, rng) -> tuple[dict, dict, dict, dict]:
    """Step 2's windows of each searched image: jittered positives, search positives, random
    failing windows (drawn from ``rng`` in image order), and the ``taken`` flags they set."""
    jit, spos, rneg, taken = {}, {}, {}, {}
    for i in ids:
        L = labels[i]
        taken[i] = np.zeros(len(L.rects), bool)
        jit[i] = jitter_positives(ds.record(i).pos, mcfg.jitter, mcfg, rng)
        good = np.flatnonzero(L.correct & (L.iou > mcfg.search_positive_iou))
        good = good[np.argsort(-L.iou[good], kind="stable")][:mcfg.search_positives]
        spos[i] = L.rects[good]
        bad = np.flatnonzero(~L.correct)
        pick = rng.choice(bad, min(mcfg.random_negatives, len(bad)), replace=False) if len(bad) else bad
        taken[i][pick] = True
        rneg[i] = L.rects[pick]
    return jit, spos, rneg, taken


def hard_negatives_all(evs: list, ds, labels: SearchLabels, k: int, taken: list, prof) -> list:
    """:func:`hard_negatives` of one image for each evaluator of ``evs`` (with its own ``taken``
    flags), the windows' features through the case-wise whitening extracted once for all of
    them (:func:`bnsae.detection.shared_margins`). Where every evaluator has the same free
    windows (every first round) each scores exactly the windows it would score alone; else all
    score the union of the free windows and each ranks its own."""
    free = [np.flatnonzero(~labels.correct & ~t) for t in taken]
    if k <= 0 or not any(len(f) for f in free):
        return [f[:0] for f in free]
    union = np.flatnonzero(np.any([~labels.correct & ~t for t in taken], axis=0))
    rec = ds.record(labels.image_id)
    rgb, depth = ds.load_rgb(rec), ds.load_depth(rec, source=prof.features.depth_source)
    same = all(np.array_equal(f, union) for f in free)
    # several: evaluators of one training set (:func:`_train`), so one feature setting, device and batch
    margins = (shared_margins(evs, rgb, depth, labels.rects[union]) if len(evs) > 1
               else [evs[0].margin(rgb, depth, labels.rects[union])])
    out = []
    for f, m in zip(free, margins):
        m = m if same else m[np.searchsorted(union, f)]
        out.append(f[np.argsort(-m, kind="stable")[:k]])
    return out


def train_search_evaluators(ds, train_ids, methods, prof=None, seed: int = 0, device=None,
                            progress: bool = False, key=None) -> list[tuple[Evaluator, dict]]:
    """:func:`train_search_evaluator` of each of ``methods`` on the same training images, the
    work that depends on no model done once for all of them: the search labels, the initial
    windows and their features (step 2: the same seeded draws for every method), and in each
    round the failing windows' features, scored by every method's network
    (:func:`hard_negatives_all`). Each method's evaluator and statistics are those it gets alone."""
    prof = prof or config.profile()
    methods = list(methods)
    mcfg = prof.mining
    rng = np.random.default_rng([seed, 8])
    fs = dataset_features(ds, prof.features, device=device, progress=False)
    lab = fs.subset(_training_rows(fs, train_ids))
    base = _Pool()
    base.add(lab.x, lab.mask, lab.y, lab.image_ids, "labelled")
    ids = [i for i in sorted({int(i) for i in lab.image_ids}) if len(ds.record(i).pos)]
    n_lab = len(ids)
    if mcfg.max_images is not None and len(ids) > mcfg.max_images:
        ids = sorted(rng.choice(ids, mcfg.max_images, replace=False).tolist())
    # every augmentation drawn here (jitter, search windows) comes from the searched images only,
    # so that a cap on them bounds the training set
    t0 = time.perf_counter()
    it = tqdm(ids, desc="mining: search labels", unit="img", leave=False) if progress else ids
    labels = {i: search_labels(ds, ds.record(i), prof) for i in it}
    jit, spos, rneg, taken0 = _initial_windows(ds, labels, ids, mcfg, rng)
    _add_windows(base, ds, jit, 1, "jitter", prof.features, device)
    _add_windows(base, ds, spos, 1, "search-positive", prof.features, device)
    _add_windows(base, ds, rneg, 0, "random-negative", prof.features, device)
    first_s = time.perf_counter() - t0
    mkey = dataclasses.asdict(mcfg)
    if mcfg.max_images is not None and mcfg.max_images >= n_lab:
        mkey["max_images"] = None
    base_key = cache.make_key("mining", mining=mkey, extra=key)
    pools, taken, evs, train_s, mine_s = [], [], [], [], []
    for m in methods:
        pool = _Pool()
        for name in ("x", "m", "y", "img", "src"):
            setattr(pool, name, list(getattr(base, name)))
        pools.append(pool)
        taken.append({i: t.copy() for i, t in taken0.items()})
        ev, s = _train(m, pool, prof, seed, device, {**base_key, "round": 0}, progress)
        evs.append(ev)
        train_s.append([s])
        mine_s.append([first_s])
    for r in range(1, mcfg.rounds + 1):
        t = time.perf_counter()
        hard = [{} for _ in methods]
        it = tqdm(ids, desc=f"mining: round {r}", unit="img", leave=False) if progress else ids
        for i in it:
            picks = hard_negatives_all(evs, ds, labels[i], mcfg.hard_negatives, [tk[i] for tk in taken], prof)
            for h, tk, pick in zip(hard, taken, picks):
                tk[i][pick] = True
                h[i] = labels[i].rects[pick]
        share = (time.perf_counter() - t) / len(methods)
        for k, m in enumerate(methods):
            t = time.perf_counter()
            _add_windows(pools[k], ds, hard[k], 0, f"hard-negative-{r}", prof.features, device)
            mine_s[k].append(share + time.perf_counter() - t)
            evs[k], s = _train(m, pools[k], prof, seed, device, {**base_key, "round": r}, progress)
            train_s[k].append(s)
    return [(ev, {"rows": p.counts(), "images_mined": len(ids), "train_seconds": ts, "mining_seconds": ms,
                  "n_train": int(sum(p.counts().values()))})
            for ev, p, ts, ms in zip(evs, pools, train_s, mine_s)]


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


def _cache_key(ds, train_ids, method, prof, seed, key) -> dict:
    """The ``detectors`` cache key: the data, the training image ids, the method, seed, the
    profile's settings that change the detector and the code versions."""
    # only what changes the detector: not how the search ranks (smooth), its batch, the cascade,
    # the experiment settings or the synthetic twin's
    full_prof = config.as_dict(prof)
    pd_ = {k: full_prof[k] for k in ("features", "sae", "bnsae", "plain_sae", "train", "search", "mining")}
    for k in ("smooth", "rerank_top", "batch", "cascade_hidden", "cascade_keep"):
        pd_["search"].pop(k, None)
    if pd_["mining"]["max_images"] is not None and pd_["mining"]["max_images"] >= len(train_ids):
        pd_["mining"]["max_images"] = None     # a cap above the image count changes nothing
    return cache.make_key(("mining", "train", "features"), root=str(ds.root), fingerprint=root_fingerprint(ds.root),
                          train_ids=sorted(int(i) for i in train_ids), method=method, seed=seed,
                          profile=pd_, extra=key)


def search_evaluator_cached(ds, train_ids, method: str = "sae+bnsae", prof=None, seed: int = 0, device=None,
                            progress: bool = False, key=None) -> tuple[Evaluator, dict]:
    """:func:`train_search_evaluator` through the atomic cache (kind ``detectors``), keyed by
    the data, the training image ids, the method, seed, profile and code versions."""
    return search_evaluators_cached(ds, train_ids, [method], prof, seed, device, progress, key)[0]


def search_evaluators_cached(ds, train_ids, methods, prof=None, seed: int = 0, device=None,
                             progress: bool = False, key=None) -> list[tuple[Evaluator, dict]]:
    """:func:`search_evaluator_cached` of each of ``methods``: the ones not in the cache are
    trained together (:func:`train_search_evaluators`), then each is read from its entry."""
    prof = prof or config.profile()
    methods = list(methods)
    keys = [_cache_key(ds, train_ids, m, prof, seed, key) for m in methods]
    missing = [m for m, k in zip(methods, keys) if not cache.entry_path("detectors", k, "pt").exists()]
    built = {}
    if len(missing) > 1:
        built = dict(zip(missing, train_search_evaluators(ds, train_ids, missing, prof, seed, device, progress, key)))
    return [cache.cached("detectors", k, "pt",
                         lambda m=m: built.pop(m, None) or train_search_evaluator(ds, train_ids, m, prof, seed,
                                                                                 device, progress, key),
                         _save, _loader(prof, device))
            for m, k in zip(methods, keys)]
