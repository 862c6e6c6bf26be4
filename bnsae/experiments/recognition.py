"""Recognition experiments: Table I, Table III and the Fig. 8 learning curves.

Protocol (Shao et al. Sec. IV; docs/method.md s.1, s.9): the paper's random split
at rectangle level, 20% test, stratified by label (7908 -> 6326 / 1582 on the
full Cornell set), repeated for each seed of the profile (the seed draws both
the split and the initialisation); every accuracy is reported as mean and
standard deviation over seeds, the paper's figure beside it. Because
rectangle shape alone is a strong shortcut on Cornell (docs/method.md s.2), every
table also gives the accuracy on the *shape-hard* test rectangles: those the
``shape`` baseline misclassifies in the same split.

Methods (names used everywhere): baselines ``chance``, ``shape``, ``jiang``,
``jiang+fpfh`` (:mod:`bnsae.baselines`, approximations of Jiang et al.), and
the network variants ``sae-l1``, ``sae-reg``, ``sae+bnsae``, ``bnsae+bnsae``
(:mod:`bnsae.models`), each scored by its softmax and, as ``NAME/svm``, by a
linear SVM on its top hidden layer (the paper's Table I protocol). The BN-SAE
variants take a reading of eqs. (5)-(10) (:data:`bnsae.models.READINGS`):
``sae+bnsae:gate``, ``bnsae+bnsae:input-mask``, ...; plain ``sae+bnsae`` is
the literal reading. Tables I and III carry a ``reading`` column.

Everything expensive is cached (:mod:`bnsae.cache`): features per dataset,
trained models per configuration, prediction tables per (method, seed, split).
"""
from __future__ import annotations

import io
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from tqdm.auto import tqdm

from .. import cache, config
from ..baselines import BASELINES, baseline_inputs, make_baseline
from ..data.cornell import CornellDataset, load_dataset
from ..data.default import default_root
from ..data.splits import group_column, kfold_indices, rectangle_split
from ..estimators import HiddenLayerSVM, NetworkEstimator
from ..features import FeatureSet, dataset_features
from ..models import DEFAULT_READING, READINGS, VARIANTS, canonical_method, is_variant, parse_method
from ..paper import PAPER_ABLATION_DROP_PP, PAPER_GAIN_PP, PAPER_TABLE1, PAPER_TABLE3, PAPER_TIME_RATIO  # noqa: F401
from ..training import data_fingerprint
from ..unlabelled import unlabelled_rows

TABLE1_METHODS = ("chance", "shape", "jiang", "jiang+fpfh", "sae-l1", "sae-reg", "sae+bnsae") + tuple(
    f"sae+bnsae:{r}" for r in READINGS if r != DEFAULT_READING)
TABLE3_METHODS = tuple(f"{b}{'' if r == DEFAULT_READING else ':' + r}" for r in READINGS
                       for b in ("bnsae+bnsae", "sae+bnsae"))
LABELS = {
    "chance": "Chance", "shape": "Rectangle shape only (logistic regression)",
    "jiang": "Jiang et al. style features (approximation)",
    "jiang+fpfh": "Jiang et al. style + FPFH (approximation)",
    "sae-l1": "Two-layer SAE, L1", "sae-reg": "Two-layer SAE, group reg. (Lenz)",
    "sae+bnsae": "SAE + BN-SAE (proposed)", "bnsae+bnsae": "Two BN-SAE layers",
}


class MethodUnavailable(RuntimeError):
    """A method that cannot run on this root (e.g. FPFH without point clouds); the message is the reason."""


def unavailable_reason(ds, name: str, cfg: config.BaselineConfig) -> str | None:
    """Why baseline ``name`` cannot run on ``ds`` at all, or None (known before computing anything)."""
    if name == "jiang+fpfh" and cfg.fpfh_source == "cloud" and not any(r.pcd_path is not None for r in ds.records):
        return "no point clouds (pcdNNNN.txt) in this root; FPFH needs them"
    return None


def label(method: str) -> str:
    """The description of a method name (a reading other than the literal one is named)."""
    base = _base_method(method)
    if is_variant(base):
        v, r = parse_method(base)
        return LABELS[v] + ("" if r == DEFAULT_READING else f", {r} reading")
    return LABELS[base]


def reading_of(method: str) -> str:
    """The reading of a BN-SAE method (``literal`` for plain names), '' for other methods."""
    base = _base_method(method)
    if not is_variant(base):
        return ""
    v, r = parse_method(base)
    return r if "bnsae" in v else ""


def paper_method(method: str) -> str:
    """The paper's row a method is compared with: every reading of a variant against the variant."""
    base = _base_method(method)
    return parse_method(base)[0] if is_variant(base) else base


# --------------------------------------------------------------------------- the study
@dataclass
class Study:
    """A dataset with its features and rectangle table, aligned row by row."""
    root: Path
    ds: CornellDataset
    features: FeatureSet
    table: pd.DataFrame          # ds.rectangles() rows that have features, same order
    prof: config.Profile
    fingerprint: str = ""
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def y(self) -> np.ndarray:
        return np.asarray(self.features.y)

    def split(self, seed: int):
        """The paper's split for ``seed``: ``(train_idx, test_idx)`` into the rows."""
        return rectangle_split(self.y, self.prof.experiment.test_fraction, seed)

    def rects(self) -> np.ndarray:
        return np.asarray(self.features.rects)


def load_study(root=None, profile: str | config.Profile | None = None, progress: bool = True) -> Study:
    """Load a Cornell-format root (default: :func:`bnsae.data.default.default_root`) and its features."""
    prof = profile if isinstance(profile, config.Profile) else config.profile(profile)
    root = Path(root) if root is not None else default_root(prof)
    ds = load_dataset(root)
    fs = dataset_features(ds, prof.features, progress=progress)
    table = ds.rectangles()
    key = pd.MultiIndex.from_arrays([np.asarray(fs.image_ids), np.asarray(fs.rect_index)])
    table = table.set_index(["image_id", "rect_index"]).loc[key].reset_index()
    if not np.array_equal(table.label.to_numpy(), np.asarray(fs.y)):
        raise RuntimeError("features and rectangle table disagree on labels")
    fp = data_fingerprint(fs.x, fs.mask, fs.y, fs.rects, fs.image_ids, fs.rect_index)
    return Study(Path(root), ds, fs, table, prof, fingerprint=fp)


# --------------------------------------------------------------------------- per-method scoring
def _row_positions(study: Study) -> np.ndarray:
    """Position in ``ds.rectangles()`` order of each feature row (for baseline inputs)."""
    full = study.ds.rectangles()
    pos = pd.Series(np.arange(len(full)), index=pd.MultiIndex.from_frame(full[["image_id", "rect_index"]]))
    return pos.loc[pd.MultiIndex.from_frame(study.table[["image_id", "rect_index"]])].to_numpy()


def _baseline_matrix(study: Study, name: str, progress: bool):
    """``(X, has_row)``: baseline inputs aligned with the study's rows (rows lacking input flagged)."""
    if name in study._cache:
        return study._cache[name]
    reason = unavailable_reason(study.ds, name, study.prof.baselines)
    if reason:
        raise MethodUnavailable(reason)

    def build():
        X, kept, skipped = baseline_inputs(name, study.ds, progress=progress, cfg=study.prof.baselines)
        return {"X": np.asarray(X), "kept": np.asarray(kept), "skipped": np.int64(skipped)}

    def save(obj, tmp):
        with open(tmp, "wb") as fh:
            np.savez(fh, **obj)

    def load(path):
        with np.load(path) as z:
            return {k: z[k] for k in z.files}

    if name in ("jiang", "jiang+fpfh"):
        key = cache.make_key("features", baseline=name, root=str(study.root), data=study.fingerprint,
                             cfg=config.as_dict(study.prof.baselines))    # "features": the crop frame
        got = cache.cached("baseline-features", key, "npz", build, save, load)
    else:
        got = build()
    where = np.full(len(study.ds.rectangles()), -1)
    where[got["kept"]] = np.arange(len(got["kept"]))
    rows = where[_row_positions(study)]
    X = got["X"]
    if not (rows >= 0).any():
        raise MethodUnavailable(f"no rectangle of this root has {name} inputs")
    out = (X[np.maximum(rows, 0)], rows >= 0)
    study._cache[name] = out
    return out


def _rows(X, idx):
    """Rows ``idx`` of a method's input: a FeatureSet (networks) or an array (baselines)."""
    return X.subset(idx) if isinstance(X, FeatureSet) else X[idx]


def method_estimators(study: Study, method: str, seed: int, test_idx=None, progress: bool = True,
                      split_key=None, train_idx=None) -> dict:
    """The unfitted estimators that score ``method``, by score name, in fitting order.

    A baseline gives one (:func:`bnsae.baselines.make_baseline`); a network variant two,
    ``variant`` (its softmax, :class:`bnsae.estimators.NetworkEstimator`, whose learning
    curve records the accuracy on the ``test_idx`` rows) and ``variant/svm``
    (:class:`bnsae.estimators.HiddenLayerSVM` on its top hidden layer, the paper's Table I
    protocol). The network pretrains also on unlabelled search windows of the ``train_idx``
    rows' images where ``TrainConfig.unlabelled_per_image`` asks (:func:`unlabelled_of`).
    An unknown name raises ``ValueError`` naming the choices.
    """
    if method in BASELINES:
        return {method: make_baseline(method, seed, cfg=study.prof.baselines)}
    if not is_variant(method):
        if ":" in method:
            parse_method(method)                        # raises, naming the bad variant or reading
        raise ValueError(f"unknown method {method!r}; choose from {BASELINES + VARIANTS} "
                         f"(BN-SAE variants also as NAME:reading, reading one of {READINGS})")
    method = canonical_method(method)
    test = None if test_idx is None else study.features.subset(test_idx)
    net = NetworkEstimator(method, study.prof, seed, progress=progress, key=split_key, test=test,
                           unlabelled=unlabelled_of(study, train_idx))
    return {method: net, f"{method}/svm": HiddenLayerSVM(net, seed, study.prof.baselines)}


def unlabelled_of(study: Study, train_idx) -> FeatureSet | None:
    """The unlabelled search windows of the images of the ``train_idx`` rows
    (:func:`bnsae.unlabelled.unlabelled_rows`); None where the profile asks for none."""
    if train_idx is None or study.prof.train.unlabelled_per_image <= 0:      # off: no data touched
        return None
    return unlabelled_rows(study.ds, np.unique(study.features.image_ids[np.asarray(train_idx)]), study.prof)


def method_inputs(study: Study, method: str, progress: bool = True):
    """``(X, has_row)``: what ``method``'s estimators take, aligned with the study's rows:
    the baseline's input matrix (rows lacking input flagged), or the study's features."""
    if method in BASELINES:
        return _baseline_matrix(study, method, progress)
    return study.features, np.ones(len(study.y), bool)


def train_network(study: Study, variant: str, train_idx, test_idx, seed: int,
                  progress: bool = True, split_key=None):
    """Whiten on the training rows, train ``variant`` (cached); returns ``(result, inputs)``
    (``inputs``: the network inputs, labels and whitener, :attr:`NetworkEstimator.inputs_`)."""
    fs = study.features
    net = NetworkEstimator(variant, study.prof, seed, progress=progress, key=split_key, test=fs.subset(test_idx),
                           unlabelled=unlabelled_of(study, train_idx)).fit(fs.subset(train_idx), study.y[train_idx])
    return net.result_, dict(net.inputs_, whitener=net.whitener_)


def score_method(study: Study, method: str, train_idx, test_idx, seed: int, progress: bool = True,
                 split_key=None) -> dict:
    """Fit ``method``'s estimators (:func:`method_estimators`) on the ``train_idx`` rows
    that have its inputs and score the ``test_idx`` rows.

    Returns ``{"scores": {name: (n_test,) P(graspable) or NaN}, "train_seconds": s,
    "estimators": {name: fitted estimator}}``; ``train_seconds`` is the network's
    training time (from the cache where it came from there), else the wall time.
    """
    t0 = time.perf_counter()
    estimators = method_estimators(study, method, seed, test_idx, progress, split_key, train_idx)
    X, has = method_inputs(study, method, progress)
    y = study.y
    tr = train_idx[has[train_idx]]
    if len(np.unique(y[tr])) < 2:
        raise MethodUnavailable(f"{len(tr)} training rectangles have {method} inputs, "
                                "not both classes")
    ok = has[test_idx]
    scores = {}
    for name, est in estimators.items():
        est.fit(_rows(X, tr), y[tr])
        s = np.full(len(test_idx), np.nan)
        if ok.any():
            s[ok] = est.predict_proba(_rows(X, test_idx[ok]))[:, 1]
        scores[name] = s
    first = next(iter(estimators.values()))
    return {"scores": scores, "train_seconds": getattr(first, "train_seconds_", time.perf_counter() - t0),
            "estimators": estimators}


def _base_method(name: str) -> str:
    """The method a score name belongs to (``sae+bnsae:literal/svm`` -> ``sae+bnsae``)."""
    base = name.split("/")[0]
    return canonical_method(base) if is_variant(base) else base


def predictions(study: Study, methods, seeds=None, progress: bool = True, test: Study | None = None) -> pd.DataFrame:
    """One row per (test rectangle, method, seed): image_id, rect_index, label, method, seed, score.

    ``test`` given: train on all of ``study``, test on all of ``test``
    (seeds then vary only the initialisation); else the paper's split per seed.
    Cached per (dataset, method, seed, split).
    """
    seeds = list(study.prof.experiment.seeds if seeds is None else seeds)
    base = list(dict.fromkeys(_base_method(m) for m in methods))
    if "shape" not in base:
        base.append("shape")                       # needed for the shape-hard column
    frames, unavailable = [], {}
    for seed in seeds:
        for m in base:
            if m in unavailable:
                continue
            try:
                frames.append(_predictions_one(study, m, seed, progress, test))
            except MethodUnavailable as e:
                unavailable[m] = str(e)
    df = pd.concat(frames, ignore_index=True)
    df.attrs["unavailable"] = unavailable          # method -> reason (shown as "not available: reason")
    return df


def _prediction_rows(target: Study, te, out: dict, seed: int) -> pd.DataFrame:
    """One row per (test rectangle ``te`` of ``target``, scored name) from :func:`score_method`'s output."""
    t = target.table
    return pd.concat([pd.DataFrame({
        "image_id": t.image_id.to_numpy()[te], "rect_index": t.rect_index.to_numpy()[te],
        "object_id": t.object_id.to_numpy()[te], "label": target.y[te], "method": name,
        "seed": seed, "score": s, "train_seconds": out["train_seconds"]})
        for name, s in out["scores"].items()], ignore_index=True)


def _cached_predictions(key: dict, build) -> pd.DataFrame:
    return cache.cached("predictions", key, "json", build,
                        lambda df, tmp: df.to_json(tmp, orient="split", index=False),
                        lambda p: pd.read_json(io.StringIO(Path(p).read_text()), orient="split"))


def _predictions_one(study: Study, method: str, seed: int, progress: bool, test: Study | None) -> pd.DataFrame:
    split_name = "paper-rect-80-20" if test is None else f"train-all-test:{test.root}"
    key = {"method": method, "seed": seed, "split": split_name, "train_root": str(study.root),
           "train_data": study.fingerprint, "test_data": test.fingerprint if test else None,
           "profile": config.recognition_key(study.prof)}

    def build():
        if test is None:
            tr, te = study.split(seed)
            out = score_method(study, method, tr, te, seed, progress, split_key={"split": split_name, "seed": seed})
            return _prediction_rows(study, te, out, seed)
        joined = _join(study, test)
        tr = np.arange(len(study.y))
        te = np.arange(len(study.y), len(joined.y))
        out = score_method(joined, method, tr, te, seed, progress, split_key={"split": split_name})
        return _prediction_rows(test, te - len(study.y), out, seed)

    return _cached_predictions(cache.make_key(("train", "features"), **key), build)


def _join(a: Study, b: Study) -> Study:
    """A study whose rows are ``a``'s then ``b``'s (for train-on-a, test-on-b)."""
    fa, fb = a.features, b.features
    fields = {}
    for name in fa.__dataclass_fields__:
        va, vb = getattr(fa, name), getattr(fb, name)
        if isinstance(va, (np.ndarray, torch.Tensor)):
            fields[name] = np.concatenate([np.asarray(va), np.asarray(vb)])
        else:
            fields[name] = va
    fs = type(fa)(**fields)
    ds = _JoinedDataset(a.ds, b.ds)
    # the two roots may share image ids (both start at pcd0100): b's are shifted to keep keys unique
    table = pd.concat([a.table, b.table.assign(image_id=b.table.image_id + _JoinedDataset.ID_OFFSET)],
                      ignore_index=True)
    return Study(a.root, ds, fs, table, a.prof, fingerprint=a.fingerprint + b.fingerprint)


class _JoinedDataset:
    """Two datasets seen as one for baseline inputs (records of a, then of b)."""

    ID_OFFSET = 10_000_000

    def __init__(self, a, b):
        self.records = list(a.records) + list(b.records)
        self._a, self._b = a, b
        self._in_a = {id(r) for r in a.records}
        self.root = a.root

    def rectangles(self):
        rb = self._b.rectangles()
        return pd.concat([self._a.rectangles(), rb.assign(image_id=rb.image_id + self.ID_OFFSET)],
                         ignore_index=True)

    def _owner(self, rec):
        return self._a if id(rec) in self._in_a else self._b

    def load_rgb(self, rec):
        return self._owner(rec).load_rgb(rec)

    def load_depth(self, rec, source="range"):
        return self._owner(rec).load_depth(rec, source)

    def load_points(self, rec):
        return self._owner(rec).load_points(rec)

    def all_rects(self):
        return np.concatenate([self._a.all_rects(), self._b.all_rects()])


# --------------------------------------------------------------------------- summaries
def accuracy_table(pred: pd.DataFrame) -> pd.DataFrame:
    """Per method: accuracy mean/std over seeds, per-seed list, shape-hard accuracy, n_test."""
    pred = pred.copy()
    pred = pred[np.isfinite(pred.score)]
    pred["correct"] = (pred.score > 0.5).astype(int) == pred.label
    shape = pred[pred.method == "shape"].set_index(["seed", "image_id", "rect_index"]).correct
    idx = pd.MultiIndex.from_frame(pred[["seed", "image_id", "rect_index"]])
    pred["shape_hard"] = ~shape.reindex(idx).fillna(True).to_numpy(bool)
    rows = []
    for m, g in pred.groupby("method", sort=False):
        per_seed = g.groupby("seed").correct.mean()
        hard = g[g.shape_hard].groupby("seed").correct.mean()
        rows.append({
            "method": m, "accuracy_mean": per_seed.mean(), "accuracy_std": per_seed.std(ddof=0),
            "accuracies": per_seed.tolist(), "n_seeds": len(per_seed),
            "shape_hard_accuracy_mean": hard.mean() if len(hard) else np.nan,
            "n_test": int(g.groupby("seed").size().mean()),
            "n_shape_hard": int(g[g.shape_hard].groupby("seed").size().mean()) if len(hard) else 0,
            "train_seconds": float(g.groupby("seed").train_seconds.first().mean()),
        })
    return pd.DataFrame(rows)


def _with_unavailable(acc: pd.DataFrame, wanted, unavailable: dict) -> pd.DataFrame:
    """``acc`` rows in ``wanted`` order; a method without a score gets a NaN row whose
    ``note`` says "not available: <reason>" (never a crash, never a silent gap)."""
    acc = acc.set_index("method")
    rows = []
    for m in wanted:
        if m in acc.index:
            rows.append(acc.loc[m].to_dict() | {"method": m, "note": ""})
        else:
            why = unavailable.get(_base_method(m), "no test rectangle has its inputs")
            rows.append({"method": m, "accuracy_mean": np.nan, "accuracy_std": np.nan, "accuracies": [],
                         "n_seeds": 0, "shape_hard_accuracy_mean": np.nan, "n_test": 0, "n_shape_hard": 0,
                         "train_seconds": np.nan, "note": f"not available: {why}"})
    return pd.DataFrame(rows, columns=["method", *acc.columns, "note"])


def table1(study: Study | None = None, methods=TABLE1_METHODS, seeds=None, progress: bool = True) -> pd.DataFrame:
    """Table I: recognition accuracy (%) of each method, softmax and linear-SVM rows, paper beside ours."""
    study = study or load_study(progress=progress)
    pred = predictions(study, methods, seeds, progress)
    acc = accuracy_table(pred)
    wanted = []
    for m in methods:
        m = _base_method(m)
        wanted.append(m)
        if is_variant(m):
            wanted.append(f"{m}/svm")
    acc = _with_unavailable(acc, wanted, pred.attrs.get("unavailable", {}))
    out = pd.DataFrame({
        "method": acc.method, "reading": [reading_of(m) for m in acc.method],
        "description": [label(m) + (" + linear SVM" if m.endswith("/svm") else
                                    " + softmax" if is_variant(_base_method(m)) else "")
                        for m in acc.method],
        "accuracy_%": 100 * acc.accuracy_mean, "std_%": 100 * acc.accuracy_std,
        "shape_hard_accuracy_%": 100 * acc.shape_hard_accuracy_mean,
        "paper_%": [PAPER_TABLE1.get(paper_method(m), np.nan) for m in acc.method],
        "n_seeds": acc.n_seeds, "n_test": acc.n_test, "n_shape_hard": acc.n_shape_hard,
    })
    out["difference_pp"] = out["accuracy_%"] - out["paper_%"]
    out["note"] = acc.note.to_numpy()
    out.attrs["split"] = f"random rectangle split, {study.prof.experiment.test_fraction:.0%} test, stratified"
    return out


def table3(study: Study | None = None, seeds=None, progress: bool = True,
           methods=TABLE3_METHODS) -> pd.DataFrame:
    """Table III: two BN-SAE layers vs SAE + BN-SAE, per reading: accuracy and training wall time."""
    study = study or load_study(progress=progress)
    methods = [canonical_method(m) for m in methods]
    pred = predictions(study, methods, seeds, progress)
    acc = _with_unavailable(accuracy_table(pred), methods, pred.attrs.get("unavailable", {}))
    acc = acc.set_index("method").loc[methods].reset_index()
    return pd.DataFrame({
        "method": acc.method, "reading": [reading_of(m) for m in acc.method],
        "description": [label(m) for m in acc.method],
        "accuracy_%": 100 * acc.accuracy_mean, "std_%": 100 * acc.accuracy_std,
        "shape_hard_accuracy_%": 100 * acc.shape_hard_accuracy_mean,
        "train_seconds": acc.train_seconds,
        "paper_accuracy_%": [PAPER_TABLE3[paper_method(m)][0] for m in acc.method],
        "paper_train_seconds": [PAPER_TABLE3[paper_method(m)][1] for m in acc.method],
    })


def learning_curves(study: Study | None = None, variants=("sae-reg", "sae+bnsae"), seed: int | None = None,
                    progress: bool = True) -> pd.DataFrame:
    """Fig. 8: train and test accuracy per iteration of the supervised stages, per variant."""
    study = study or load_study(progress=progress)
    seed = study.prof.experiment.seeds[0] if seed is None else seed
    tr, te = study.split(seed)
    frames = []
    for v in variants:
        res, _ = train_network(study, v, tr, te, seed, progress,
                               split_key={"split": "paper-rect-80-20", "seed": seed})
        h = res.history
        h = h[h.stage.isin(["softmax", "finetune"])].copy()
        h["variant"] = v
        h["step"] = np.arange(1, len(h) + 1)
        frames.append(h)
    return pd.concat(frames, ignore_index=True)


def trained(study: Study, variant: str, seed: int | None = None, progress: bool = True):
    """The cached model of ``variant`` on the paper split for ``seed``, with its inputs."""
    seed = study.prof.experiment.seeds[0] if seed is None else seed
    tr, te = study.split(seed)
    return train_network(study, variant, tr, te, seed, progress,
                         split_key={"split": "paper-rect-80-20", "seed": seed})


# --------------------------------------------------------------------------- CLI backend
def evaluate_methods(train_root, methods, test_root=None, seeds: int | None = None, profile=None,
                     predictions_csv: str | None = None, progress: bool = True, folds: int | None = None,
                     split: str = "image") -> dict:
    """``python -m bnsae evaluate``: per method accuracy mean/std/per-seed, shape-hard accuracy, seconds.

    With ``folds``: k-fold cross-validation over images or objects (``split``);
    ``accuracies`` are then per fold.
    """
    if folds and test_root is not None:
        raise ValueError("cross-validation folds and a separate test root exclude each other")
    prof = config.profile(profile)
    for m in methods:                                   # a bad name fails before any feature is computed
        if _base_method(m) not in BASELINES and not is_variant(_base_method(m)):
            if ":" in m:
                parse_method(m.split("/")[0])
            raise ValueError(f"unknown method {m!r}; choose from {BASELINES + VARIANTS} "
                             f"(BN-SAE variants also as NAME:reading, reading one of {READINGS})")
    seed_list = list(prof.experiment.seeds if seeds is None else range(seeds))
    study = load_study(train_root, prof, progress)
    if folds:
        cv = cross_validation(study, methods, folds, split, seed_list[0], progress).set_index("method")
        b = _base_method
        return {m: {"accuracy_mean": float(cv.loc[b(m), "accuracy_mean"]),
                    "accuracy_std": float(cv.loc[b(m), "accuracy_std"]),
                    "accuracies": [float(v) for v in cv.loc[b(m), "per_fold"]],
                    "shape_hard_accuracy_mean": float(cv.loc[b(m), "shape_hard_accuracy_mean"]),
                    "train_seconds": float(cv.loc[b(m), "train_seconds"]), "n_test": int(cv.loc[b(m), "n_test"]),
                    "protocol": f"{folds}-fold {split}-wise"} for m in methods}
    test = load_study(test_root, prof, progress) if test_root else None
    pred = predictions(study, methods, seed_list, progress, test=test)
    acc = accuracy_table(pred).set_index("method")
    out = {}
    unavailable = pred.attrs.get("unavailable", {})
    for m in methods:
        if m in unavailable:
            out[m] = {"not_available": unavailable[m]}
            continue
        if _base_method(m) not in acc.index:
            raise ValueError(f"unknown method {m!r}")
        r = acc.loc[_base_method(m)]
        out[m] = {"accuracy_mean": float(r.accuracy_mean), "accuracy_std": float(r.accuracy_std),
                  "accuracies": [float(a) for a in r.accuracies],
                  "shape_hard_accuracy_mean": None if np.isnan(r.shape_hard_accuracy_mean)
                  else float(r.shape_hard_accuracy_mean),
                  "train_seconds": float(r.train_seconds), "n_test": int(r.n_test)}
    if predictions_csv:
        sel = pred[pred.method.isin([_base_method(m) for m in methods])]
        cols = ["image_id", "rect_index", "label", "method", "seed", "score"]
        with cache.atomic_path(Path(predictions_csv)) as tmp:
            sel[cols].to_csv(tmp, index=False)
    return out


def separability_check(study: Study, seed: int = 0) -> pd.DataFrame:
    """Is the data trivially separable? Chance, majority class, shape only, and a
    linear classifier (logistic regression) on the raw 24x24x7 patches, on the
    paper split for ``seed``: accuracy (%) on the test rectangles."""
    tr, te = study.split(seed)
    y = study.y
    raw = np.asarray(study.features.x) * (np.asarray(study.features.mask) > 0.75)
    lin = make_pipeline(StandardScaler(), LogisticRegression(C=0.01, max_iter=500))
    lin.fit(raw[tr], y[tr])
    shape = make_baseline("shape", seed, cfg=study.prof.baselines).fit(study.rects()[tr], y[tr])
    chance = make_baseline("chance", seed, cfg=study.prof.baselines).fit(None, None)
    majority = float(np.mean(y[te] == np.bincount(y[tr]).argmax()))
    rows = [("chance (random score)", float(np.mean(chance.predict(np.zeros(len(te))) == y[te]))),
            ("majority class", majority),
            ("shape only (w, h, w/h)", float(np.mean(shape.predict(study.rects()[te]) == y[te]))),
            ("linear on raw patches", float(np.mean(lin.predict(raw[te]) == y[te])))]
    return pd.DataFrame(rows, columns=["classifier", "accuracy_%"]).assign(
        **{"accuracy_%": lambda d: 100 * d["accuracy_%"]})


def cross_validation(study: Study, methods, k: int | None = None, split: str = "image", seed: int = 0,
                     progress: bool = True) -> pd.DataFrame:
    """Recognition accuracy by k-fold cross-validation over images or objects (Lenz's protocols).

    One row per method: mean and standard deviation over folds, per-fold
    accuracies, and the shape-hard accuracy (test rectangles the ``shape``
    baseline gets wrong in the same fold). Cached per (data, method, fold).
    """
    k = k or study.prof.experiment.folds
    acc = accuracy_table(cross_validation_predictions(study, methods, k, split, seed, progress))
    acc = acc.rename(columns={"accuracies": "per_fold", "n_seeds": "folds"})
    methods = list(dict.fromkeys(_base_method(m) for m in methods))
    wanted = [m for m in methods if m in set(acc.method)] + [m for m in acc.method if m not in methods]
    out = acc.set_index("method").loc[wanted].reset_index()
    out.attrs["protocol"] = f"{k}-fold {split}-wise cross-validation (seed {seed})"
    return out


def cv_split_key(split: str, k: int, fold: int, seed: int) -> dict:
    """The model-cache ``key`` of fold ``fold``'s networks in :func:`cross_validation_predictions`
    (the detection experiment's labelled-rectangle evaluators use it where their folds are these)."""
    return {"split": f"{split}-{k}fold", "fold": fold, "seed": seed}


def _cv_key(study: Study, method: str, fold: int, k: int, split: str, seed: int) -> dict:
    """The prediction-cache key of ``method`` on fold ``fold`` in :func:`cross_validation_predictions`."""
    return cache.make_key(("train", "features"), method=method, fold=fold, k=k, split=split, seed=seed,
                          train_root=str(study.root), train_data=study.fingerprint,
                          profile=config.recognition_key(study.prof))


def cross_validation_predictions(study: Study, methods, k: int | None = None, split: str = "image", seed: int = 0,
                                 progress: bool = True) -> pd.DataFrame:
    """The per-rectangle predictions behind :func:`cross_validation` (column ``seed`` holds the fold)."""
    k = k or study.prof.experiment.folds
    folds = kfold_indices(group_column(study.table, split), k, seed)
    base = list(dict.fromkeys([_base_method(m) for m in methods] + ["shape"]))
    frames = []
    for f, (tr, te) in enumerate(folds):
        for m in base:
            def build(m=m, tr=tr, te=te, f=f):
                out = score_method(study, m, tr, te, seed, progress, split_key=cv_split_key(split, k, f, seed))
                return _prediction_rows(study, te, out, seed=f)     # 'seed' column holds the fold

            frames.append(_cached_predictions(_cv_key(study, m, f, k, split, seed), build))
    return pd.concat(frames, ignore_index=True)


def _cv_cached(study: Study, method: str, k: int, split: str, seed: int) -> bool:
    return all(cache.entry_path("predictions", _cv_key(study, m, f, k, split, seed), "json").exists()
               for m in (_base_method(method), "shape") for f in range(k))


def _fill_one(study: Study, method: str, k: int, split: str, seed: int) -> None:
    cross_validation_predictions(study, [method], k, split, seed, progress=False)


MAX_WORKERS = 8        # processes of fill_cross_validation at most (each holds torch and a study)


def _cpus() -> int:
    """The CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def fill_cross_validation(tasks, workers: int | None = None, progress: bool = True) -> int:
    """Compute the cache entries of :func:`cross_validation_predictions` for ``tasks``, tuples
    ``(study, method, k, split, seed)``, in ``workers`` processes at once (default: the CPUs this
    process may use, at most :data:`MAX_WORKERS`; on a CPU device only: a GPU trains one at a
    time), skipping those already cached; returns how many ran. A later
    :func:`cross_validation_predictions` of the same reads them from the cache.

    For many small trainings, each on one thread (:func:`bnsae.training.algorithm1` trains a
    problem of the real sample's size on one): a 2-core machine then trains two at once. Each
    entry is what the caller's own call would compute (the same code, seeds and thread count);
    with one worker, or one task to run, nothing runs here. Tasks run in order, as many at once as
    there are workers: tasks that share a cached part (a layer 1: one study, fold seed and the
    first layer of ``sae-reg`` and ``sae+bnsae``) are best far apart, or one waits for the other."""
    todo = [t for t in tasks if not _cv_cached(*t)]
    workers = min(len(todo), workers or _cpus(), MAX_WORKERS)
    if workers < 2 or config.device().type != "cpu":
        return 0
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_fill_one, *t) for t in todo]
        for fut in tqdm(as_completed(futures), total=len(futures), desc=f"cross-validation, {workers} processes",
                        unit="run", disable=not progress, leave=False):
            fut.result()
    return len(todo)
