"""Command line: ``python -m bnsae {data,features,evaluate,detect,train,predict,reproduce} ...``.

Every command prints its result (``--json``: one JSON object on stdout) and
exits non-zero with one readable line on stderr, without a traceback, for
bad paths, bad options and malformed data.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise CLIError(f"{self.prog}: {message}")


def _existing_dir(p: str) -> Path:
    path = Path(p).expanduser()
    if not path.exists():
        raise CLIError(f"{path}: no such folder")
    if not path.is_dir():
        raise CLIError(f"{path}: is a file, not a dataset folder")
    return path


# --------------------------------------------------------------------------- data
def cmd_data_check(a) -> int:
    from .data.check import check_root
    ds = check_root(_existing_dir(a.root), quick=a.quick, progress=not a.quiet and not a.json)
    r = ds.report
    if a.json:
        keys = ("images", "objects", "positive", "negative", "dropped_nan", "no_depth", "empty_files")
        d = {k: getattr(r, k) for k in keys}
        d.update({k: v for k, v in r.as_dict().items() if k not in d and k != "root"})
        d["bad_files"] = r.bad_files
        print(json.dumps(d))
    else:
        print(f"Cornell root {r.root}" + (" (quick check: names and rectangle files only)" if a.quick else ""))
        print(r.summary())
        for line in r.details:
            print("  " + line)
        for b in r.bad_files:
            print(f"{b['file']}: {b['problem']}", file=sys.stderr)
        if r.bad_files:
            print(f"error: {r.root}: {len(r.bad_files)} bad file(s), listed above; "
                  f"{r.bad_images} image(s) unusable", file=sys.stderr)
    return 2 if r.bad_files else 0


def cmd_data_synth(a) -> int:
    from .data.twin import write_synthetic_dataset
    out = Path(a.out).expanduser()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise CLIError(f"{out}: already exists and is not empty")
    write_synthetic_dataset(out, images=a.images, seed=a.seed, pointclouds=a.pointclouds,
                            progress=not a.quiet)
    from .data.cornell import load_dataset
    print(json.dumps(load_dataset(out).report.as_dict()))
    return 0


def cmd_data_fetch(a) -> int:
    from .data.fetch import default_urls, fetch
    urls = a.url or (None if a.archive else default_urls(a.mirror))
    report = fetch(a.out, urls=urls, archives=[Path(p) for p in a.archive or []])
    print(json.dumps(report.as_dict()))
    return 0


def cmd_data_calibrate(a) -> int:
    from .experiments.calibration import print_table
    print_table(_existing_dir(a.twin), _existing_dir(a.real), recognition=a.recognition, profile=a.profile)
    return 0


# --------------------------------------------------------------------------- features
def _with_features(prof, a):
    """``prof`` with the feature preset / table option of ``--preset`` / ``--table-plane``."""
    from . import config
    table = getattr(a, "table_plane", None)
    return config.with_feature_preset(prof, getattr(a, "preset", None),
                                      **({} if table is None else {"remove_table_plane": table}))


def cmd_features(a) -> int:
    import numpy as np
    from . import config
    from .data.cornell import load_dataset
    from .features import dataset_features, prepare_inputs
    ds = load_dataset(_existing_dir(a.root))
    prof = _with_features(config.profile(a.profile), a)
    fs = dataset_features(ds, prof.features, progress=not a.quiet, raw=a.raw)
    if a.raw:       # steps 1-6 only: no case-wise or dataset whitening
        x, mask = fs.x, fs.mask
    else:
        x, _, _, _, _ = prepare_inputs(fs, None, prof.features)   # whitened with ROOT's own statistics
        mask = None
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from .cache import atomic_path
    arrays = dict(X=np.asarray(x, dtype=np.float32), y=fs.y, image_ids=fs.image_ids,
                  object_ids=fs.object_ids, rect_index=fs.rect_index)
    if a.raw:
        arrays.update(masks=np.asarray(mask, dtype=np.float32), rects=fs.rects.astype(np.float32))
    with atomic_path(out, clean_stale=True) as tmp, open(tmp, "wb") as fh:    # a killed run's temp files go
        np.savez(fh, **arrays)
    print(json.dumps({"out": str(out), "rectangles": int(len(fs.y)), "features": int(x.shape[1]),
                      "raw": bool(a.raw), "preset": prof.features.preset,
                      "remove_table_plane": bool(prof.features.remove_table_plane),
                      "skipped_images": int(getattr(fs, "skipped", 0))}))
    return 0


# --------------------------------------------------------------------------- models
def _check_repeats(a) -> None:
    if a.repeats is None:
        return
    if a.repeats < 1:
        raise CLIError(f"--repeats must be at least 1, not {a.repeats}")
    if not a.folds or a.test:
        raise CLIError("--repeats needs --folds (repeated cross-validation) and no --test")


def _print_repeated(res: dict) -> None:
    """The text form of :func:`_repeated_result`: per-method figures, then paired differences."""
    from .experiments import noise_floor as nf
    import pandas as pd
    print(res["protocol"])
    print(nf.format_summary(pd.DataFrame(res["methods"])))
    if res["differences"]:
        print(nf.format_differences(pd.DataFrame(res["differences"])))


def _repeated_result(per_image, methods) -> dict:
    """Summary and paired differences (every later method minus each earlier one) as JSON-able."""
    from .experiments import noise_floor as nf
    names = list(dict.fromkeys(per_image.method))
    pairs = [(names[j], names[i]) for i in range(len(names)) for j in range(i + 1, len(names))]
    summary = nf.method_summary(per_image)
    diffs = nf.differences(per_image, pairs) if pairs else None
    return {"protocol": per_image.attrs["protocol"], "methods": summary.to_dict(orient="records"),
            "differences": [] if diffs is None else diffs.to_dict(orient="records")}


def cmd_evaluate(a) -> int:
    from . import config
    from .experiments.recognition import evaluate_methods
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    if a.folds and a.test:
        raise CLIError("--folds and --test exclude each other")
    _check_repeats(a)
    if a.repeats is not None:
        from .experiments.noise_floor import repeated_recognition
        from .experiments.recognition import load_study
        prof = _with_features(config.profile(a.profile), a)
        study = load_study(_existing_dir(a.train), prof, progress=not a.quiet)
        per_image = repeated_recognition(study, methods, a.folds, a.split, a.repeats, progress=not a.quiet)
        res = _repeated_result(per_image, methods)
        print(json.dumps(res)) if a.json else _print_repeated(res)
        return 0
    res = evaluate_methods(_existing_dir(a.train), methods,
                           test_root=_existing_dir(a.test) if a.test else None,
                           seeds=a.seeds, profile=_with_features(config.profile(a.profile), a),
                           predictions_csv=a.predictions,
                           progress=not a.quiet, folds=a.folds, split=a.split)
    if a.json:
        print(json.dumps(res))
    else:
        for m, r in res.items():
            print(f"{m:>12}: not available: {r['not_available']}" if "not_available" in r else
                  f"{m:>12}: {100 * r['accuracy_mean']:.2f} +- {100 * r['accuracy_std']:.2f} %")
    return 0


MODERN_METHODS = ("grconvnet", "ggcnn")


def _check_detect_flags(a) -> None:
    """``detect``'s metric and output options: in range, and only where they apply."""
    if not 0.0 <= a.iou_threshold < 1.0:
        raise CLIError(f"--iou-threshold must be in [0, 1), not {a.iou_threshold}")
    if not 0.0 <= a.angle_threshold <= 90.0:
        raise CLIError(f"--angle-threshold must be in [0, 90] degrees, not {a.angle_threshold}")
    if a.n_grasps < 1:
        raise CLIError(f"--n-grasps must be at least 1, not {a.n_grasps}")
    if a.vis is not None and Path(a.vis).expanduser().is_file():
        raise CLIError(f"{a.vis}: --vis is a folder (one PNG per test image), not a file")
    custom = [f for f, on in (("--model", a.model), ("--vis", a.vis), ("--n-grasps", a.n_grasps != 5),
                              ("--iou-threshold", a.iou_threshold != 0.25),
                              ("--angle-threshold", a.angle_threshold != 30.0)) if on]
    if custom and a.repeats is not None:
        raise CLIError(f"{custom[0]} does not go with --repeats")
    if custom and any(m.strip() in MODERN_METHODS for m in a.method.split(",")):
        raise CLIError(f"{custom[0]} applies to the BN-SAE search, not to --method {a.method}")
    if a.model and a.folds:
        raise CLIError("--model evaluates a saved detector on --test (or --train) as it is: no --folds")
    if a.crop is not None and a.method not in MODERN_METHODS:
        raise CLIError(f"--crop applies to --method grconvnet or ggcnn, not to {a.method}")


def _print_detection(res: dict) -> None:
    """The text form of ``detect``'s result: each figure with its spread, then the rest."""
    print(f"{res['method']} ({res['detector']}, {res['protocol']}): {res['images']} images; "
          f"spread: {res['spread']}")
    for name in ("top1", "topk", "oracle", "mean_best_iou"):
        if name in res:
            label = f"top-{res['n_grasps']}" if name == "topk" else name
            per = res.get(f"{name}_per_fold")
            print(f"  {label:>13}: {res[name]:.3f} +- {res[name + '_std']:.3f}" + (f"  per fold {per}" if per else ""))
    for k in ("per_object", "vis", "model", "images_also_trained_on"):
        if res.get(k):
            print(f"  {k}: {res[k]}")


def _detect_modern(a, prof, ds) -> dict:
    from .detector import summarise
    from .modern.evaluate import modern_detection
    if a.test:
        raise CLIError(f"--test: --method {a.method} runs cross-validated on --train only")
    per_image, summary = modern_detection(ds, a.method, a.folds, a.split, a.crop or "object", prof=prof,
                                          progress=not a.quiet)
    return {"method": a.method, "detector": summary["detector"], "n_grasps": 5,
            "protocol": f"{summary['folds']}-fold {a.split}-wise", **summarise(per_image.rename(columns={"top5": "topk"})),
            "per_object": per_image.groupby("object_name").best_iou.mean().round(4).to_dict()}


def cmd_detect(a) -> int:
    _check_repeats(a)
    _check_detect_flags(a)
    from . import config
    from .data.cornell import load_dataset
    prof = config.profile(a.profile)
    if a.repeats is not None:
        from .experiments.noise_floor import repeated_detection
        methods = [m.strip() for m in a.method.split(",") if m.strip()]
        per_image = repeated_detection(load_dataset(_existing_dir(a.train)), methods, a.folds, a.split, a.repeats,
                                       prof, progress=not a.quiet, detector=a.detector)
        res = _repeated_result(per_image, methods)
        print(json.dumps(res)) if a.json else _print_repeated(res)
        return 0
    ds = load_dataset(_existing_dir(a.train))
    if a.method in MODERN_METHODS:
        res = _detect_modern(a, prof, ds)
    else:
        res = _detect_bnsae(a, prof, ds)
    print(json.dumps(res)) if a.json else _print_detection(res)
    return 0


def _detect_bnsae(a, prof, ds) -> dict:
    """``detect`` of a BN-SAE variant: a saved model (``--model``), train/test (``--test``) or
    cross-validation (the cached runs of :func:`bnsae.experiments.detection.detection_results`
    at the default metric, else :func:`bnsae.detector.evaluate_folds`)."""
    from .detector import Detector, evaluate_folds, evaluate_model, summarise
    vis, draw = None, None
    if a.vis is not None:
        from .detector_cli import draw_grasps
        vis = Path(a.vis).expanduser()
        vis.mkdir(parents=True, exist_ok=True)

        def draw(rec, rgb, grasps, title):
            draw_grasps(vis / f"pcd{rec.image_id:04d}.grasps.png", rgb, grasps, title=title, gt=rec.pos)
    kw = dict(n_grasps=a.n_grasps, iou_threshold=a.iou_threshold, angle_threshold=a.angle_threshold, draw=draw)
    detector = a.detector or prof.experiment.detector
    if a.model or a.test:
        test = _existing_dir(a.test) if a.test else ds.root
        model = a.model or Detector.train(ds, a.method, prof, progress=not a.quiet, detector=detector)
        per_image, s = evaluate_model(model, test, progress=not a.quiet, **kw)
        res = {**s, "protocol": "saved model" if a.model else "train/test", "test_root": str(test)}
        res.update(method=s["method"], detector=s["detector"])
    elif vis is not None or (a.n_grasps, a.iou_threshold, a.angle_threshold) != (5, 0.25, 30.0):
        per_image = evaluate_folds(ds, a.method, a.folds, a.split, prof, detector=detector, progress=not a.quiet, **kw)
        res = {"method": a.method, "detector": detector, **summarise(per_image)}
    else:
        from .experiments.detection import detection_results
        per_image, _ = detection_results(ds, [a.method], a.folds, a.split, prof, progress=not a.quiet,
                                         detector=detector)
        per_image = per_image.rename(columns={"top5": "topk"})
        res = {"method": a.method, "detector": detector, **summarise(per_image)}
    if "protocol" not in res:
        res["protocol"] = f"{int(a.folds or prof.experiment.folds)}-fold {a.split}-wise"
    res.update(n_grasps=a.n_grasps, iou_threshold=a.iou_threshold, angle_threshold=a.angle_threshold,
               vis=None if vis is None else str(vis),
               per_object=per_image.groupby("object_name").best_iou.mean().round(4).to_dict() if len(per_image) else {})
    return res


def cmd_reproduce(a) -> int:
    from .reproduce import reproduce
    out = reproduce(data=a.data, profile=a.profile, out=a.out, progress=not a.quiet)
    print(f"report: {out / 'REPORT.md'}")
    return 0


# --------------------------------------------------------------------------- parser
def _feature_options(p) -> None:
    from .config import FEATURE_PRESETS
    p.add_argument("--preset", choices=FEATURE_PRESETS, default=None,
                   help="feature preset (docs/features.md; default: the profile's)")
    p.add_argument("--table-plane", dest="table_plane", action=argparse.BooleanOptionalAction, default=None,
                   help="subtract the fitted table surface before cropping (default: the preset's)")


_REPEATS_HELP = ("repeat the --folds cross-validation R times, each with another grouping (fold seeds 0..R-1), "
                 "and print each method's figures with their spread and the paired bootstrap intervals "
                 "over images of the differences (bnsae.experiments.noise_floor)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m bnsae", description=__doc__.splitlines()[0])
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    d = sub.add_parser("data", help="inspect, generate, fetch or calibrate Cornell-format data")
    dsub = d.add_subparsers(dest="data_command", required=True, parser_class=_Parser)
    c = dsub.add_parser("check", help="the load report of a Cornell root")
    c.add_argument("root")
    c.add_argument("--json", action="store_true")
    c.add_argument("--quick", action="store_true",
                   help="names and rectangle files only; do not open the images, depth and point clouds")
    c.set_defaults(func=cmd_data_check)
    s = dsub.add_parser("synth", help="write a synthetic Cornell-format dataset")
    s.add_argument("out")
    s.add_argument("--images", type=int, default=885)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--pointclouds", type=int, default=10)
    s.set_defaults(func=cmd_data_synth)
    f = dsub.add_parser("fetch", help="download and unpack the real dataset, then verify it")
    f.add_argument("out")
    f.add_argument("--url", action="append", help="archive URL (repeatable); default: the original archives")
    f.add_argument("--archive", action="append", help="a local archive (e.g. downloaded by hand)")
    f.add_argument("--mirror", choices=("original", "webarchive"), default="original")
    f.set_defaults(func=cmd_data_fetch)
    ca = dsub.add_parser("calibrate", help="the calibration table of a twin root against a real root")
    ca.add_argument("--twin", required=True, help="the synthetic root")
    ca.add_argument("--real", required=True, help="the real Cornell root (e.g. the 61-image sample)")
    ca.add_argument("--recognition", action="store_true",
                    help="add the network rows (trains networks on many folds: minutes)")
    ca.add_argument("--profile", default=None)
    ca.set_defaults(func=cmd_data_calibrate)

    fe = sub.add_parser("features", help="Lenz features of every usable rectangle of ROOT")
    fe.add_argument("root")
    fe.add_argument("--out", required=True)
    fe.add_argument("--profile", default=None)
    fe.add_argument("--raw", action="store_true",
                    help="features before any whitening (steps 1-6), with masks and the file's rectangles")
    _feature_options(fe)
    fe.set_defaults(func=cmd_features)

    ev = sub.add_parser("evaluate", help="recognition accuracy of methods (Table I)")
    ev.add_argument("--train", required=True)
    ev.add_argument("--test")
    ev.add_argument("--methods", required=True, help="comma-separated, e.g. shape,sae-reg,sae+bnsae; BN-SAE "
                    "variants take a reading of the mask: sae+bnsae:gate, bnsae+bnsae:input-mask, ...")
    ev.add_argument("--seeds", type=int, default=None)
    ev.add_argument("--profile", default=None)
    ev.add_argument("--predictions", help="CSV of per-rectangle scores")
    ev.add_argument("--folds", type=int, default=None,
                    help="k-fold cross-validation instead of the paper's 80/20 split")
    ev.add_argument("--split", choices=("image", "object"), default="image", help="fold grouping (with --folds)")
    ev.add_argument("--repeats", type=int, default=None, help=_REPEATS_HELP)
    ev.add_argument("--json", action="store_true")
    _feature_options(ev)
    ev.set_defaults(func=cmd_evaluate)

    de = sub.add_parser("detect", help="grasp detection accuracy (Lenz search)")
    de.add_argument("--train", required=True)
    de.add_argument("--test")
    de.add_argument("--method", default="sae+bnsae", help="a network variant (sae+bnsae, ...), or grconvnet / "
                    "ggcnn (bnsae.modern, cross-validated on the same folds); with --repeats, comma-separated")
    de.add_argument("--folds", type=int, default=None)
    de.add_argument("--split", choices=("image", "object"), default="image", help="fold grouping")
    de.add_argument("--repeats", type=int, default=None, help=_REPEATS_HELP)
    de.add_argument("--detector", choices=("mined", "paper"), default=None,
                    help="mined: trained for the search (hard-negative mining, default); paper: labelled rectangles only")
    de.add_argument("--iou-threshold", dest="iou_threshold", type=float, default=0.25,
                    help="rectangle metric: IoU with a labelled positive above this (default 0.25)")
    de.add_argument("--angle-threshold", dest="angle_threshold", type=float, default=30.0,
                    help="rectangle metric: angle within this many degrees (default 30)")
    de.add_argument("--n-grasps", dest="n_grasps", type=int, default=5,
                    help="top-k: an image counts when one of its k best grasps is correct (default 5)")
    de.add_argument("--vis", default=None, metavar="DIR",
                    help="draw every test image's top grasps beside its labelled positives into DIR")
    de.add_argument("--model", default=None, metavar="FILE",
                    help="evaluate a detector saved by `train` on --test (or --train) without retraining")
    de.add_argument("--crop", choices=("object", "gt"), default=None,
                    help="grconvnet / ggcnn: the crop, centred on the object found by background subtraction "
                    "(object, default) or on the image's ground truth (gt, the GR-ConvNet release's protocol)")
    de.add_argument("--profile", default=None)
    de.add_argument("--json", action="store_true")
    de.set_defaults(func=cmd_detect)

    _detector_parsers(sub)

    r = sub.add_parser("reproduce", help="run the notebook suite and write REPORT.md")
    r.add_argument("--data", default=None, help="Cornell root (default: $BNSAE_DATA, data/cornell, synthetic)")
    r.add_argument("--profile", choices=("paper", "ci", "lesson"), default=None)
    r.add_argument("--out", default=None)
    r.set_defaults(func=cmd_reproduce)
    return p


def cmd_train(a) -> int:
    from .detector_cli import cmd_train
    return cmd_train(a)


def cmd_predict(a) -> int:
    from .detector_cli import cmd_predict
    return cmd_predict(a)


def _detector_parsers(sub) -> None:
    """``train`` and ``predict`` (:mod:`bnsae.detector_cli`)."""
    t = sub.add_parser("train", help="train a grasp detector on a Cornell-format root and save it to one file")
    t.add_argument("--data", required=True, help="Cornell-format root (e.g. ../shared/cornell)")
    t.add_argument("--out", required=True, help="model file to write (e.g. model.bnsae)")
    t.add_argument("--method", default="sae+bnsae")
    t.add_argument("--detector", choices=("mined", "paper"), default="mined",
                   help="mined: trained for the search (hard-negative mining, default); paper: labelled "
                        "rectangles only")
    t.add_argument("--exclude-objects", dest="exclude_objects", default=None, metavar="NAMES",
                   help="comma-separated z.txt object names (or ids) whose images are left out of training")
    t.add_argument("--profile", default=None)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=cmd_train)

    p = sub.add_parser("predict", help="the ranked grasps of RGB-D images from a saved detector")
    p.add_argument("--model", required=True, help="a file written by `train`")
    p.add_argument("--rgb", required=True, help="RGB image (PNG, JPEG), a folder or a glob")
    p.add_argument("--depth", required=True,
                   help="depth: float TIFF (m, Cornell), 16-bit PNG (mm, RealSense/Kinect) or .npy; a folder or a glob")
    p.add_argument("--depth-unit", dest="depth_unit", choices=("m", "mm"), default=None,
                   help="default: integer pixels mm, float pixels mm if their median exceeds 20, else m")
    p.add_argument("--background", default=None, help="the same scene without the object (object region)")
    p.add_argument("--top", type=int, default=5, help="grasps per image (default 5)")
    p.add_argument("--vis", default=None, help="PNG with the grasps drawn (a folder for several images)")
    p.add_argument("--json", action="store_true", help="one JSON object per image, one line each")
    p.set_defaults(func=cmd_predict)


def main(argv=None) -> int:
    from .cache import CacheError
    from .data.cornell import CornellFormatError
    try:
        a = build_parser().parse_args(argv)
        if getattr(a, "profile", None):
            from . import config
            config.profile(a.profile)          # validate early
        return a.func(a)
    except CLIError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (CornellFormatError, CacheError, FileNotFoundError, NotADirectoryError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        from .cache import write_error
        err = write_error(e, getattr(e, "filename", None))
        if err is e:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 2
    except Exception as e:
        from .data.fetch import FetchError
        from .reproduce import NotebookFailed
        if isinstance(e, (FetchError, NotebookFailed)):
            print(f"error: {e}", file=sys.stderr)
            return 2
        raise
    except KeyboardInterrupt:
        print("interrupted; run the same command again to resume from the cache", file=sys.stderr)
        return 130
