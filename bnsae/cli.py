"""Command line: ``python -m bnsae {data,features,evaluate,detect,reproduce} ...``.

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


def cmd_detect(a) -> int:
    _check_repeats(a)
    if a.repeats is not None:
        from . import config
        from .data.cornell import load_dataset
        from .experiments.noise_floor import repeated_detection
        methods = [m.strip() for m in a.method.split(",") if m.strip()]
        per_image = repeated_detection(load_dataset(_existing_dir(a.train)), methods, a.folds, a.split, a.repeats,
                                       config.profile(a.profile), progress=not a.quiet, detector=a.detector)
        res = _repeated_result(per_image, methods)
        print(json.dumps(res)) if a.json else _print_repeated(res)
        return 0
    from .experiments.detection import detect_command
    res = detect_command(_existing_dir(a.train), test_root=_existing_dir(a.test) if a.test else None,
                         method=a.method, folds=a.folds, profile=a.profile, progress=not a.quiet,
                         detector=a.detector, split=a.split)
    print(json.dumps(res) if a.json else "\n".join(f"{k}: {v}" for k, v in res.items()))
    return 0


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
    de.add_argument("--method", default="sae+bnsae", help="a network variant; with --repeats, comma-separated")
    de.add_argument("--folds", type=int, default=None)
    de.add_argument("--split", choices=("image", "object"), default="image", help="fold grouping")
    de.add_argument("--repeats", type=int, default=None, help=_REPEATS_HELP)
    de.add_argument("--detector", choices=("mined", "paper"), default=None,
                    help="mined: trained for the search (hard-negative mining, default); paper: labelled rectangles only")
    de.add_argument("--profile", default=None)
    de.add_argument("--json", action="store_true")
    de.set_defaults(func=cmd_detect)

    r = sub.add_parser("reproduce", help="run the notebook suite and write REPORT.md")
    r.add_argument("--data", default=None, help="Cornell root (default: $BNSAE_DATA, data/cornell, synthetic)")
    r.add_argument("--profile", choices=("paper", "ci"), default=None)
    r.add_argument("--out", default=None)
    r.set_defaults(func=cmd_reproduce)
    return p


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
