"""Grasp detection as a tool: train once, keep the detector in one file, ask it about any RGB-D image.

A :class:`Detector` is the evaluator of eq. (3), ``G* = argmax_G P(y = 1 | X(G))`` (Shao et al.),
with Lenz et al.'s one-pass search (:func:`bnsae.detection.detect`, docs/method.md s.8):

* :meth:`Detector.train` fits it on every usable image of a Cornell-format root, as
  ``python -m bnsae detect --test`` does (:func:`bnsae.experiments.detection.detect_on`, the same
  cache entries): by default the evaluator trained for the search (:mod:`bnsae.mining`:
  Algorithm 1 on the labelled rectangles plus the search windows of the training images, with a
  round of hard negatives), or ``detector="paper"``, Algorithm 1 on the labelled rectangles only;
* :meth:`Detector.save` / :meth:`Detector.load`: one versioned file (:data:`FORMAT`, below);
* :meth:`Detector.predict`: the ranked grasp rectangles of one image (:class:`Grasps`), read and
  checked by :mod:`bnsae.data.rgbd` (units, sizes);
* :func:`evaluate_model`: a saved detector's top-1 / top-5 on a Cornell-format test root, judged
  by the rectangle metric (:func:`bnsae.experiments.detection.judge`), without retraining.

The file is a :func:`torch.save` of a dict that holds tensors, strings and plain numbers only, so
that :func:`torch.load` reads it with ``weights_only=True`` (no code runs on loading):

========================  =====================================================================
``format``                ``"bnsae-detector"``
``format_version``        :data:`FORMAT` [1]; another version is refused
``method``, ``detector``  e.g. ``"sae+bnsae"``, ``"mined"``; ``seed`` the training seed
``model``                 :func:`bnsae.models.model_payload`: the architecture (JSON: variant,
                          input size, hidden sizes, layer configs) and the state dict of both
                          layers and the softmax classifier
``whitener``              :meth:`bnsae.features.FeatureWhitener.state_dict` (Lenz step 7's
                          training-set mean and scale of the 4032 inputs), as tensors
``features``, ``search``  JSON: the feature configuration (preset, ...) and the search settings
``profile``               JSON: the whole profile the detector was trained under
                          (:func:`bnsae.config.as_dict`)
``training_data``         JSON: the root, its cache fingerprint (the content hash shortened), the
                          SHA-256 of its files' contents, its image count, the ids trained on
                          and the SHA-256 of each one's RGB file (:func:`evaluate_model` flags
                          test images the model saw)
``stats``                 JSON: what training reported (rows per source, seconds)
========================  =====================================================================

A file of another format version, a damaged or truncated file, or a file that is not a detector
raises :class:`ModelFileError` (a ``ValueError``: ``python -m bnsae`` prints it as one line and
exits with status 2).
"""
from __future__ import annotations

import dataclasses
import io
import json
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from scipy.special import expit
from tqdm.auto import tqdm

from . import __version__, config
from .cache import atomic_path
from .config import Profile, SearchConfig
from .data.cornell import CornellDataset, content_sha256, file_sha256, load_dataset, root_fingerprint
from .data.rgbd import Frame, read_frame, to_metres, to_search_frame
from .detection import Detection, Evaluator, detect
from .estimators import NetworkEstimator
from .experiments.detection import DETECTORS, fold_evaluator
from .features import FeatureWhitener, dataset_features
from .metrics import ANGLE_TOL_DEG, IOU_THRESH, ranked_figures
from .mining import search_evaluator_cached
from .models import model_from_payload, model_payload
from .rectangles import rect_params

FORMAT = ("bnsae-detector", 1)
"""The file format's name and version (the ``format`` and ``format_version`` entries)."""

_JSON_ENTRIES = ("features", "search", "profile", "training_data", "stats")


class ModelFileError(ValueError):
    """A model file that cannot be used: one line naming the file and the problem."""


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Grasps:
    """The ranked grasps of one image, best first, in the image file's pixel coordinates.

    ``rects (K, 4, 2)``: vertices ``p1..p4`` (docs/architecture.md: ``p1->p2`` the gripper's
    closing direction, its length the opening ``width``; ``p2->p3`` along the plates, ``height``).
    ``score (K,)``: what the search ranked on, as a probability: ``sigm`` of the window's logit
    margin averaged over its stride neighbours and, for the best ``SearchConfig.rerank_top``,
    over the patch's mirrors and half turn (:func:`bnsae.detection.detect`): it decreases with
    the rank over those first ``rerank_top`` (300) grasps, and again over the rest, ranked behind
    them. ``p_graspable (K,)``: the window's own ``P(y = 1 | X(G))`` (eq. 3), which need not.
    ``n_candidates``: windows searched; ``size``: the file's ``(width, height)``; ``scale``: file
    pixels per search pixel; ``seconds``: the search's time.
    """
    rects: np.ndarray
    score: np.ndarray
    p_graspable: np.ndarray
    n_candidates: int
    size: tuple
    scale: float = 1.0
    seconds: float = 0.0

    def __len__(self) -> int:
        return len(self.rects)

    def params(self) -> tuple:
        """``(cx, cy, angle_deg in [0, 180), width, height)`` arrays (:func:`bnsae.rectangles.rect_params`)."""
        cx, cy, th, w, h = rect_params(self.rects)
        return cx, cy, np.mod(np.rad2deg(th), 180.0), w, h

    def to_frame(self) -> pd.DataFrame:
        """One row per grasp: ``rank, cx, cy, angle_deg, width, height, score, p_graspable,
        x1, y1, ..., x4, y4``."""
        cx, cy, ang, w, h = self.params()
        d = {"rank": np.arange(len(self)), "cx": cx, "cy": cy, "angle_deg": ang, "width": w, "height": h,
             "score": self.score, "p_graspable": self.p_graspable}
        for k in range(4):
            d[f"x{k + 1}"], d[f"y{k + 1}"] = self.rects[:, k, 0], self.rects[:, k, 1]
        return pd.DataFrame(d)

    def to_list(self) -> list[dict]:
        """JSON-able: one dict per grasp (``corners`` the four vertices as ``[x, y]``)."""
        cx, cy, ang, w, h = self.params()
        return [{"rank": k, "cx": float(cx[k]), "cy": float(cy[k]), "angle_deg": float(ang[k]),
                 "width": float(w[k]), "height": float(h[k]), "score": float(self.score[k]),
                 "p_graspable": float(self.p_graspable[k]), "corners": self.rects[k].tolist()}
                for k in range(len(self))]


# --------------------------------------------------------------------------- helpers
def user_mode(path) -> None:
    """Give a file written through a private temporary file the mode a plain ``open`` would
    (0666 less the umask), so that a saved model or drawing is readable like any other file."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)


def _from_dict(cls, d: dict):
    """A config dataclass from :func:`bnsae.config.as_dict`'s dict (lists back to tuples)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise KeyError(f"{cls.__name__} has no field(s) {unknown}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def profile_from_dict(d: dict) -> Profile:
    """Inverse of ``config.as_dict(profile)``: fields the file lacks take the paper defaults."""
    kw = {}
    for f in dataclasses.fields(Profile):
        if f.name == "name":
            continue
        if f.name in d:
            kw[f.name] = _from_dict(type(getattr(config.PROFILES["paper"], f.name)), d[f.name])
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(Profile)})
    if unknown:
        raise KeyError(f"Profile has no field(s) {unknown}")
    return Profile(name=d["name"], **kw)


def _held_back(ds: CornellDataset, objects) -> set:
    """Ids of the images of ``objects`` (z.txt names, case-insensitive, or object ids); an
    object the root does not have is an error naming it."""
    names = {str(o).strip().lower() for o in objects if str(o).strip()}
    found = {r.image_id for r in ds.records
             if str(r.object_name).lower() in names or str(r.object_id) in names}
    known = {str(r.object_name).lower() for r in ds.records} | {str(r.object_id) for r in ds.records}
    missing = sorted(names - known)
    if missing:
        raise ValueError(f"{ds.root}: no object named {missing[0]!r} in z.txt (held back from training)")
    return found


def _as_dataset(root_or_ds) -> CornellDataset:
    return root_or_ds if isinstance(root_or_ds, CornellDataset) else load_dataset(Path(root_or_ds).expanduser())


# --------------------------------------------------------------------------- the detector
class Detector:
    """A trained grasp detector (module docstring): evaluator, search settings, provenance."""

    def __init__(self, evaluator: Evaluator, prof: Profile, method: str, detector: str = "mined",
                 seed: int = 0, training_data: dict | None = None, stats: dict | None = None):
        self.evaluator = evaluator
        self.profile = prof
        self.method = method
        self.detector = detector
        self.seed = int(seed)
        self.training_data = dict(training_data or {})
        self.stats = dict(stats or {})

    @property
    def search(self) -> SearchConfig:
        return self.profile.search

    def __repr__(self) -> str:
        td = self.training_data
        return (f"Detector({self.method}, {self.detector}, profile {self.profile.name}, trained on "
                f"{td.get('images_trained', '?')} images of {td.get('root', '?')})")

    # ---------------------------------------------------------------- training
    @classmethod
    def train(cls, root_or_ds, method: str = "sae+bnsae", prof=None, seed: int = 0, progress: bool = True,
              detector: str = "mined", device=None, exclude_objects=()) -> "Detector":
        """Train on every usable image (depth and a positive rectangle) of a Cornell-format root
        or :class:`~bnsae.data.cornell.CornellDataset`, exactly as
        :func:`bnsae.experiments.detection.detect_on` does (and through the same caches), but
        for the images of ``exclude_objects`` (z.txt object names or ids), held back e.g. to
        ask the detector about an object it never saw."""
        prof = config.profile(prof)
        if detector not in DETECTORS:
            raise ValueError(f"detector must be one of {DETECTORS}, not {detector!r}")
        ds = _as_dataset(root_or_ds)
        fs = dataset_features(ds, prof.features, progress=progress)
        held = _held_back(ds, exclude_objects)
        keep = np.flatnonzero(~np.isin(fs.image_ids, sorted(held)))
        if len(keep) == 0:
            raise ValueError(f"{ds.root}: no usable image left to train on once {list(exclude_objects)} are held back")
        fs = fs.subset(keep) if held else fs
        ids = sorted({int(i) for i in fs.image_ids})
        key = {"experiment": "detection", "split": "train-all", **({"held_back": sorted(held)} if held else {})}
        if detector == "mined":
            ev, stats = search_evaluator_cached(ds, ids, method, prof, seed, device=device, progress=progress,
                                                key=key)
        else:
            net = NetworkEstimator(method, prof, seed, progress=progress, key={**key, "root": str(ds.root)})
            ev = Evaluator.from_estimator(net.fit(fs), batch=prof.search.batch)
            stats = {"n_train": int(len(fs.y)), "train_seconds": [float(getattr(net, "train_seconds_", 0.0))]}
        if progress:
            tqdm.write(f"hashing the training data of {ds.root}")
        data = {"root": str(ds.root), "fingerprint": root_fingerprint(ds.root), "content_sha256": content_sha256(ds.root),
                "images": len(ds.records), "images_trained": len(ids), "image_ids": ids,
                "held_back_objects": sorted({ds.record(i).object_name for i in held}), "held_back_images": sorted(held),
                "rgb_sha256": [file_sha256(ds.record(i).rgb_path) for i in ids], "rectangles": int(len(fs.y))}
        return cls(ev, prof, method, detector, seed, data, stats)

    # ---------------------------------------------------------------- the file
    def payload(self) -> dict:
        """The dict :meth:`save` writes (module docstring)."""
        w = self.evaluator.whitener.state_dict()
        entries = {"features": config.as_dict(self.evaluator.feature_cfg or self.profile.features),
                   "search": config.as_dict(self.search), "profile": config.as_dict(self.profile),
                   "training_data": self.training_data, "stats": self.stats}
        return {"format": FORMAT[0], "format_version": FORMAT[1], "bnsae": __version__,
                "method": self.method, "detector": self.detector, "seed": self.seed,
                "model": model_payload(self.evaluator.model),
                "whitener": {k: torch.as_tensor(np.asarray(v)) for k, v in w.items()},
                **{k: json.dumps(v, sort_keys=True) for k, v in entries.items()}}

    def save(self, path) -> Path:
        """Write the detector to ``path`` atomically (a killed run leaves no partial file)."""
        path = Path(path).expanduser()
        if path.is_dir():
            raise ModelFileError(f"{path}: is a folder, expected a model file name")
        buf = io.BytesIO()
        torch.save(self.payload(), buf)
        with atomic_path(path, clean_stale=True) as tmp:
            tmp.write_bytes(buf.getvalue())
            user_mode(tmp)
        return path

    @classmethod
    def load(cls, path, device=None) -> "Detector":
        """Read a file written by :meth:`save`; :class:`ModelFileError` if it cannot be used."""
        path = Path(path).expanduser()
        p = read_payload(path)
        try:
            entries = {k: json.loads(p[k]) for k in _JSON_ENTRIES}
            prof = profile_from_dict(entries["profile"])
            fcfg = _from_dict(type(prof.features), entries["features"])
            prof = dataclasses.replace(prof, features=fcfg, search=_from_dict(SearchConfig, entries["search"]))
            whitener = FeatureWhitener.from_state_dict({k: v.numpy() for k, v in p["whitener"].items()})
            model = model_from_payload(p["model"])
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as e:
            raise ModelFileError(f"{path}: damaged model file ({type(e).__name__}: {e})") from None
        dev = device or config.device()
        ev = Evaluator(whitener, model.to(dev), fcfg, device=dev, batch=prof.search.batch)
        return cls(ev, prof, str(p["method"]), str(p["detector"]), int(p["seed"]), entries["training_data"],
                   entries["stats"])

    # ---------------------------------------------------------------- prediction
    def detect(self, rgb: np.ndarray, depth: np.ndarray, background: np.ndarray | None = None) -> Detection:
        """Lenz's one-pass search (:func:`bnsae.detection.detect`) on a 640x480 image, depth in
        metres, with this detector's evaluator and search settings: every candidate, ranked."""
        return detect(rgb, depth, self.evaluator, self.search, background=background)

    def frame(self, rgb, depth, background=None, depth_unit: str | None = None) -> Frame:
        """The search frame of an image given as arrays or file paths (:mod:`bnsae.data.rgbd`)."""
        if isinstance(rgb, (str, Path)) or isinstance(depth, (str, Path)):
            if not (isinstance(rgb, (str, Path)) and isinstance(depth, (str, Path))):
                raise ValueError("predict: give rgb and depth both as arrays or both as file paths")
            return read_frame(rgb, depth, depth_unit, background)
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"predict: rgb must be an (H, W, 3) uint8 array, not {rgb.dtype} {rgb.shape}")
        d, unit = to_metres(np.asarray(depth), "depth array", depth_unit)
        if d.shape != rgb.shape[:2]:
            raise ValueError(f"predict: depth of shape {d.shape} for an RGB image of {rgb.shape[:2]}")
        bg = None
        if background is not None:
            bg = np.asarray(background)
            if bg.shape != rgb.shape:
                raise ValueError(f"predict: background of shape {bg.shape} for an RGB image of {rgb.shape}")
        H, W = rgb.shape[:2]
        r, d, bg, scale = to_search_frame(rgb, d, bg, "rgb array")
        return Frame(r, d, bg, (W, H), scale, unit)

    def predict(self, rgb, depth, top: int | None = 5, background=None, depth_unit: str | None = None) -> Grasps:
        """The ``top`` best grasps (None: every candidate) of one image, best first.

        ``rgb``: an ``(H, W, 3)`` uint8 array or an image file; ``depth``: an ``(H, W)`` array or
        a depth file (``.tiff``, 16-bit ``.png``, ``.npy``), unit ``depth_unit`` (``"m"``, ``"mm"``;
        None: detected, :data:`bnsae.data.rgbd.UNIT_RULE`); ``background``: an image of the same
        scene without the object (array or file), which gives the search its object region
        (Lenz); without it the object is what stands above the fitted table. Images of another
        4:3 size are searched at 640x480 and the rectangles mapped back (:mod:`bnsae.data.rgbd`).
        """
        return self.predict_frame(self.frame(rgb, depth, background, depth_unit), top)

    def predict_frame(self, f: Frame, top: int | None = 5) -> Grasps:
        """:meth:`predict` on a :class:`bnsae.data.rgbd.Frame` (e.g. from :func:`bnsae.data.rgbd.read_frame`)."""
        t = time.perf_counter()
        det = self.detect(f.rgb, f.depth, f.background)
        secs = time.perf_counter() - t
        k = len(det.rects) if top is None else min(int(top), len(det.rects))
        return Grasps(rects=f.to_original(det.rects[:k]), score=expit(np.asarray(det.ranked_on[:k], np.float64)),
                      p_graspable=np.asarray(det.scores[:k], np.float64), n_candidates=int(det.n_candidates),
                      size=tuple(f.size), scale=float(f.scale), seconds=secs)


def read_payload(path) -> dict:
    """The dict of a detector file, checked for format and version (:class:`ModelFileError`)."""
    path = Path(path).expanduser()
    if not path.exists():
        raise ModelFileError(f"{path}: model file not found")
    if path.is_dir():
        raise ModelFileError(f"{path}: is a folder, expected a model file")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ModelFileError(f"{path}: cannot read model file ({e.strerror or e})") from None
    if not data.startswith(b"PK\x03\x04"):
        raise ModelFileError(f"{path}: not a bnsae model file (no torch.save archive; write one with "
                             f"`python -m bnsae train`)")
    try:
        p = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelFileError(f"{path}: damaged or truncated model file ({first[:160]})") from None
    except Exception as e:  # weights_only refuses pickled objects: not a file this module wrote
        raise ModelFileError(f"{path}: not a bnsae model file ({type(e).__name__})") from None
    if not isinstance(p, dict) or p.get("format") != FORMAT[0]:
        what = p.get("format") if isinstance(p, dict) else type(p).__name__
        raise ModelFileError(f"{path}: not a bnsae detector file (format {what!r}, expected {FORMAT[0]!r})")
    if p.get("format_version") != FORMAT[1]:
        raise ModelFileError(f"{path}: model file format version {p.get('format_version')!r}, this bnsae "
                             f"reads version {FORMAT[1]}; retrain it with `python -m bnsae train`")
    missing = [k for k in ("method", "detector", "seed", "model", "whitener", *_JSON_ENTRIES) if k not in p]
    if missing:
        raise ModelFileError(f"{path}: damaged model file (no {', '.join(missing)})")
    return p


# --------------------------------------------------------------------------- evaluation
FIGURES = {"correct": "top1", "topk": "topk", "oracle": "oracle", "best_iou": "mean_best_iou"}
"""Per-image columns of :func:`_judged` -> the names of the figures :func:`summarise` gives."""


def _judged(rects, pos, n_grasps: int, iou_threshold: float, angle_threshold: float) -> dict:
    """:func:`bnsae.metrics.ranked_figures` at the given thresholds, its top-``n_grasps`` figure
    named ``topk`` (``n_grasps`` is the user's)."""
    f = ranked_figures(rects, pos, n_grasps, angle_tol_deg=angle_threshold, iou_thresh=iou_threshold)
    f["topk"] = f.pop("top5")
    return f


def summarise(per_image: pd.DataFrame) -> dict:
    """Each figure of :data:`FIGURES` with its spread: over folds (mean of the per-fold means,
    their standard deviation, ``spread: "std over K folds"``) when ``per_image`` has a ``fold``
    column with several folds, else over images (the mean and its standard error)."""
    folds = per_image["fold"].nunique() if "fold" in per_image and len(per_image) else 1
    out = {"images": int(len(per_image))}
    for col, name in FIGURES.items():
        if col not in per_image or not len(per_image):
            continue
        v = per_image[col].astype(float)
        if folds > 1:
            by = v.groupby(per_image["fold"]).mean()
            out[name], out[f"{name}_std"] = float(by.mean()), float(by.std(ddof=0))
            out[f"{name}_per_fold"] = [round(float(x), 4) for x in by]
        else:
            out[name] = float(v.mean())
            out[f"{name}_std"] = float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("nan")
    out["spread"] = f"std over {folds} folds" if folds > 1 else f"standard error over {len(per_image)} images"
    return out


def _judged_row(det: Detection, rec, rgb, n_grasps, iou_threshold, angle_threshold, draw, title) -> dict:
    """One searched image's row; ``draw(rec, rgb, grasps, title)`` (if given) gets its top
    ``n_grasps`` as :class:`Grasps` (e.g. to draw them beside ``rec.pos``)."""
    if draw is not None:
        k = min(n_grasps, len(det.rects))
        draw(rec, rgb, Grasps(det.rects[:k], expit(np.asarray(det.ranked_on[:k], np.float64)),
                              np.asarray(det.scores[:k], np.float64), int(det.n_candidates), rgb.shape[1::-1]), title)
    return {"image_id": int(rec.image_id), "object_id": rec.object_id, "object_name": rec.object_name,
            **_judged(det.rects, rec.pos, n_grasps, iou_threshold, angle_threshold),
            "score": float(expit(det.ranked_on[0])) if len(det.rects) else np.nan,
            "n_candidates": int(det.n_candidates), "top": None if det.top is None else det.top.tolist()}


def evaluate_model(model, test_root, prof=None, progress: bool = True, n_grasps: int = 5,
                   iou_threshold: float = IOU_THRESH, angle_threshold: float = ANGLE_TOL_DEG, draw=None):
    """A saved detector (``model``: its file, or a :class:`Detector`) on every usable image of
    a Cornell-format ``test_root``, no retraining.

    Each image (depth and a positive rectangle) is searched with the file's search settings
    (``prof``: search with ``prof.search`` instead) and judged by :func:`_judged`; ``draw``
    as in :func:`_judged_row` (``python -m bnsae detect --vis`` draws each image).
    Returns ``(per_image, summary)``: a DataFrame with one row per image and a dict
    (:func:`summarise`'s figures and spreads, what the model was trained on, and
    ``images_also_trained_on``: the ids of test images whose RGB file has the same bytes as one
    the model was trained on)."""
    det = model if isinstance(model, Detector) else Detector.load(model)
    name = "the detector" if isinstance(model, Detector) else Path(model).name
    search = det.search if prof is None else config.profile(prof).search
    ds = load_dataset(Path(test_root).expanduser())
    recs = [r for r in ds.records if r.has_depth and len(r.pos)]
    rows = []
    src = det.profile.features.depth_source
    for rec in tqdm(recs, desc=f"detect with {name}", unit="img", disable=not progress):
        rgb = ds.load_rgb(rec)
        t = time.perf_counter()
        d = detect(rgb, ds.load_depth(rec, source=src), det.evaluator, search, background=ds.load_background(rec))
        secs = time.perf_counter() - t
        rows.append({"method": det.method, "detector": det.detector,
                     **_judged_row(d, rec, rgb, n_grasps, iou_threshold, angle_threshold, draw,
                                   f"pcd{rec.image_id:04d}: {det.method}, top {n_grasps}"), "seconds": secs})
    per_image = pd.DataFrame(rows)
    td = det.training_data
    seen = set(td.get("rgb_sha256", []))
    overlap = [int(i) for i in per_image.get("image_id", []) if file_sha256(ds.record(int(i)).rgb_path) in seen]
    summary = {"model": None if isinstance(model, Detector) else str(model), "method": det.method, "detector": det.detector,
               "profile": det.profile.name, "test_root": str(ds.root), **summarise(per_image),
               "skipped": len(ds.records) - len(per_image),
               "trained_on": {k: td.get(k) for k in ("root", "images_trained", "content_sha256")},
               "images_also_trained_on": overlap}
    return per_image, summary


def evaluate_folds(ds, method: str = "sae+bnsae", folds: int | None = None, split: str = "image", prof=None,
                   seed: int = 0, detector: str | None = None, n_grasps: int = 5,
                   iou_threshold: float = IOU_THRESH, angle_threshold: float = ANGLE_TOL_DEG, draw=None,
                   progress: bool = True) -> pd.DataFrame:
    """:func:`bnsae.experiments.detection.detection_accuracy`'s cross-validation (the same
    folds, cached evaluators and held-out images, the profile's cap included) judged by
    :func:`_judged` at the given thresholds (``draw`` as in :func:`_judged_row`) -> one row per
    held-out image (``fold`` column; :func:`summarise` gives the figures)."""
    prof = config.profile(prof)
    detector = detector or prof.experiment.detector
    folds = int(folds or prof.experiment.folds)
    cap = prof.experiment.detection_images_per_fold
    rows = []
    for f in range(folds):
        ev, held_out = fold_evaluator(ds, method, f, folds, split, prof, seed, detector=detector)
        if cap is not None and len(held_out) > cap:
            held_out = np.sort(np.random.default_rng([seed, f]).choice(held_out, cap, replace=False))
        for iid in tqdm(held_out, desc=f"detect {method} fold {f + 1}/{folds}", unit="img", disable=not progress):
            rec = ds.record(int(iid))
            rgb = ds.load_rgb(rec)
            d = detect(rgb, ds.load_depth(rec, source=prof.features.depth_source), ev, prof.search,
                       background=ds.load_background(rec))
            rows.append({"method": method, "detector": detector, "fold": f,
                         **_judged_row(d, rec, rgb, n_grasps, iou_threshold, angle_threshold, draw,
                                       f"pcd{rec.image_id:04d} (fold {f + 1}): {method}, top {n_grasps}")})
    return pd.DataFrame(rows)
