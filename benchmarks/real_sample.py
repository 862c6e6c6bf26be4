"""The baseline on the real 61-image Cornell sample: recognition and detection on repeated
object-wise folds, with intervals (issue 39; bnsae.experiments.noise_floor).

For ``sae-reg``, ``sae+bnsae`` and the gate reading ``sae+bnsae:gate`` (``--methods``) it
prints

* recognition accuracy on ``--repeats`` x ``--folds`` object-wise folds (each repeat another
  grouping of the 16 objects), the mean over repeats of the pooled held-out accuracy with its
  spread over repeats and folds and a 95% bootstrap interval over images;
* detection top-1, top-5 and the search's ceiling on ``--detection-repeats`` x ``--folds``
  object-wise folds (the profile's detector, ``mined`` by default), the same figures;
* the paired differences of the methods (paired bootstrap over images, same draw for both
  methods and every repeat) with the decision rule's reading;

and writes ``--out`` (default ``benchmarks/real_sample.json``, committed): the protocol, the
configuration, the seconds, the matmul peak measured in the same run, the tables, and every
per-image row (method, repeat, image, object, fold, rectangles and how many were right), so
that a later change pairs with it image by image:

    .venv/bin/python benchmarks/real_sample.py                      # the baseline (writes the JSON)
    .venv/bin/python benchmarks/real_sample.py --compare-with benchmarks/real_sample.json --out /tmp/new.json
        # after a change: the same figures, then this run minus the file's, per method and metric,
        # paired per (repeat, image)
    .venv/bin/python benchmarks/real_sample.py --no-detection --repeats 3    # recognition only
    .venv/bin/python benchmarks/real_sample.py --repeats 1 --methods sae+bnsae --detection-repeats 3 \
        --detection-methods sae+bnsae,sae+bnsae:gate,sae+bnsae:input-mask,sae+bnsae:input-filter \
        --out benchmarks/real_sample_readings.json
        # each BN-mask reading as the search's evaluator, paired with the literal one
        # (docs/decisions.md, "The BN-mask reading of the detector's evaluator")
    .venv/bin/python benchmarks/real_sample.py --unlabelled 0,50 --out benchmarks/real_sample_unlabelled.json
        # the unlabelled pretraining (recognition): each training image's K random search windows in
        # the two autoencoders' pretraining, against none (docs/decisions.md, "Unlabelled pretraining")
    .venv/bin/python benchmarks/real_sample.py --ablation --out /tmp/ablation.json
        # the symmetries' ablation (recognition): off, train only, train and test, and train and test
        # with the shifts along the closing axis or the zooms added (docs/decisions.md, "Patch symmetries")

Sized to run in at most 20 minutes on 2 CPU cores from an empty cache (``--repeats`` and
``--detection-repeats``; the seconds of each part are printed and stored, with the float32
matmul peak of the same run, so that a slower machine is recognised as such). Every result
is cached (bnsae.cache): a second run with the same code and data takes seconds.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from bnsae import config
from bnsae.data.cornell import load_dataset
from bnsae.data.default import real_sample_root
from bnsae.experiments import noise_floor as nf
from bnsae.experiments.recognition import load_study
from bnsae.figures import rank_table
from bnsae.timing import matmul_peak_gflops

HERE = Path(__file__).resolve().parent
METHODS = ("sae-reg", "sae+bnsae", "sae+bnsae:gate")
PAIRS = (("sae+bnsae", "sae-reg"), ("sae+bnsae:gate", "sae+bnsae"), ("sae+bnsae:gate", "sae-reg"))
SYMMETRY_FIELDS = ("symmetries", "symmetry_train", "symmetry_test")
INVARIANCE_GROUPS = {"shift": ("shift+", "shift-"), "zoom": ("zoom-in", "zoom-out")}     # --invariances


def _records(df: pd.DataFrame) -> list:
    return json.loads(df.to_json(orient="records"))


def _table(rows: list, metrics) -> pd.DataFrame:
    out = pd.DataFrame(rows)
    out.attrs["metrics"] = tuple(metrics)
    return out


def compare(this: dict, other: dict) -> list:
    """This run minus ``other`` (a previous JSON of this script) per part, method and metric,
    paired per (repeat, image): rows of :func:`bnsae.experiments.noise_floor.paired_difference`."""
    rows = []
    for part in ("recognition", "detection"):
        if part not in this or part not in other:
            continue
        metrics = this[part]["metrics"]
        a = nf.tagged(_table(this[part]["per_image"], metrics), "this")
        b = nf.tagged(_table(other[part]["per_image"], metrics), "previous")
        both = nf.combine(a, b)
        shared = sorted(set(pd.DataFrame(this[part]["per_image"]).method)
                        & set(pd.DataFrame(other[part]["per_image"]).method))
        for m in shared:
            for metric in metrics:
                d = nf.paired_difference(both, f"{m} [this]", f"{m} [previous]", metric)
                rows.append({"part": part, **d, "metric": nf.METRIC_NAMES.get(metric, metric),
                             "decision": nf.decide(d)})
    return rows


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", default=None, help="Cornell root (default: the shared real sample)")
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3, help="recognition: repeats of the object-wise folds")
    p.add_argument("--detection-repeats", type=int, default=1, help="detection: repeats of the object-wise folds")
    p.add_argument("--detection-methods", default="sae+bnsae", help="methods searched (each a mined evaluator a fold)")
    p.add_argument("--no-detection", action="store_true")
    p.add_argument("--ablation", action="store_true",
                   help="instead: the symmetries' ablation on recognition (off, train, train+test, and each "
                        "--invariances group added), paired per method")
    p.add_argument("--ablation-methods", default="sae-reg,sae+bnsae")
    p.add_argument("--invariances", default="shift,zoom",
                   help="ablation: groups of features.symmetries.INVARIANCES added to train+test (comma list of "
                        f"{', '.join(INVARIANCE_GROUPS)}; empty for none)")
    p.add_argument("--unlabelled", default=None,
                   help="instead: the unlabelled pretraining on recognition, windows per training image as a comma "
                        "list (0: none; e.g. 0,50), each against the first, paired per --ablation-methods")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--out", default=str(HERE / "real_sample.json"))
    p.add_argument("--compare-with", default=None, help="a previous JSON of this script: paired differences")
    return p


def _names(text: str) -> list:
    return [m.strip() for m in text.split(",") if m.strip()]


def _part(per_image: pd.DataFrame, pairs) -> dict:
    """A part of the JSON: protocol, metrics, per-method summary, paired differences, rows."""
    return {"protocol": per_image.attrs["protocol"], "metrics": list(per_image.attrs["metrics"]),
            "train_seconds": per_image.attrs.get("train_seconds"),
            "summary": _records(nf.method_summary(per_image)),
            "differences": _records(nf.differences(per_image, pairs)) if pairs else [],
            "per_image": _records(per_image)}


def _print_part(title: str, part: dict) -> None:
    print(title)
    print(nf.format_summary(pd.DataFrame(part["summary"])))
    if part["differences"]:
        print(nf.format_differences(pd.DataFrame(part["differences"])))


def ablation_pairs(methods, extra) -> list:
    """``(change, reference)`` pairs of the ablation, per method: train only and train+test against
    off, train+test against train only, each invariance group against train+test."""
    pairs = []
    for m in methods:
        t = lambda name: f"{m} [{name}]"
        pairs += [(t("train"), t("off")), (t("train+test"), t("off")), (t("train+test"), t("train"))]
        pairs += [(t(f"train+test{g}"), t("train+test")) for g in extra]
    return pairs


def run_ablation(study, a, out: dict) -> None:
    """The symmetries' ablation (recognition) into ``out["ablation"]``."""
    methods = _names(a.ablation_methods)
    groups = _names(a.invariances)
    unknown = [g for g in groups if g not in INVARIANCE_GROUPS]
    if unknown:
        raise SystemExit(f"--invariances: unknown {unknown}; choose from {sorted(INVARIANCE_GROUPS)}")
    extra = {f"+{g}": INVARIANCE_GROUPS[g] for g in groups}
    t = time.perf_counter()
    profiles = nf.symmetry_profiles(study.prof, extra)
    table = nf.configurations_recognition(study, methods, profiles, a.folds, "object", a.repeats)
    out["seconds"]["ablation"] = time.perf_counter() - t
    out["ablation"] = {**_part(table, ablation_pairs(methods, extra)),
                       "configurations": {n: {k: getattr(p.train, k) for k in SYMMETRY_FIELDS}
                                          for n, p in profiles.items()}}
    _print_part(f"symmetries' ablation, recognition, {table.attrs['protocol']} ({out['seconds']['ablation']:.0f} s)",
                out["ablation"])


def run_unlabelled(study, a, out: dict) -> None:
    """The unlabelled pretraining's ablation (recognition) into ``out["unlabelled"]``."""
    methods = _names(a.ablation_methods)
    counts = [int(k) for k in _names(a.unlabelled)]
    if len(counts) < 2 or min(counts) < 0:
        raise SystemExit(f"--unlabelled {a.unlabelled!r}: two or more window counts, 0 or more (e.g. 0,50)")
    t = time.perf_counter()
    profiles = nf.unlabelled_profiles(study.prof, counts)
    table = nf.configurations_recognition(study, methods, profiles, a.folds, "object", a.repeats)
    out["seconds"]["unlabelled"] = time.perf_counter() - t
    names = list(profiles)
    pairs = [(f"{m} [{n}]", f"{m} [{names[0]}]") for m in methods for n in names[1:]]
    out["unlabelled"] = {**_part(table, pairs), "windows_per_image": counts}
    _print_part(f"unlabelled pretraining, recognition, {table.attrs['protocol']} "
                f"({out['seconds']['unlabelled']:.0f} s)", out["unlabelled"])


def detection_pairs(methods) -> list:
    """The pairs :data:`PAIRS` among ``methods``, and every other BN-mask reading searched against
    the literal ``sae+bnsae`` (which reading detects best, docs/decisions.md)."""
    pairs = [q for q in PAIRS if set(q) <= set(methods)]
    if "sae+bnsae" in methods:
        pairs += [(m, "sae+bnsae") for m in methods
                  if m.startswith("sae+bnsae:") and (m, "sae+bnsae") not in pairs]
    return pairs


def run_baseline(study, root, a, out: dict) -> None:
    """Recognition and detection of the methods into ``out``."""
    prof = study.prof
    methods = _names(a.methods)
    t = time.perf_counter()
    rec = nf.repeated_recognition(study, methods, a.folds, "object", a.repeats)
    out["seconds"]["recognition"] = time.perf_counter() - t
    out["recognition"] = _part(rec, [q for q in PAIRS if set(q) <= set(methods)])
    _print_part(f"recognition, {rec.attrs['protocol']} ({out['seconds']['recognition']:.0f} s)", out["recognition"])
    if a.no_detection:
        return
    dmethods = _names(a.detection_methods)
    t = time.perf_counter()
    det = nf.repeated_detection(load_dataset(root), dmethods, a.folds, "object", a.detection_repeats, prof)
    out["seconds"]["detection"] = time.perf_counter() - t
    out["detection"] = _part(det, detection_pairs(dmethods))
    _print_part(f"detection ({prof.experiment.detector} detector), {det.attrs['protocol']} "
                f"({out['seconds']['detection']:.0f} s)", out["detection"])
    ranks = rank_table(det, dmethods)                 # where the true grasp ranks, all repeats pooled
    out["detection"]["ranks"] = json.loads(ranks.reset_index().to_json(orient="records"))
    print(f"where the first correct window ranks ({det.attrs['protocol']}, images of all repeats):")
    print(ranks.to_string())


def main(argv=None) -> dict:
    a = _parser().parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    root = Path(a.root) if a.root else real_sample_root()
    if root is None:
        raise SystemExit("no real Cornell sample found (../shared/cornell); pass --root")
    prof = config.profile("paper")
    t_all = time.perf_counter()
    peak0 = matmul_peak_gflops()
    out = {"root": str(root), "profile": prof.name, "folds": a.folds, "split": "object",
           "train": {k: getattr(prof.train, k) for k in SYMMETRY_FIELDS},
           "detector": prof.experiment.detector, "torch_threads": torch.get_num_threads(), "seconds": {}}
    study = load_study(root, prof, progress=False)
    if a.ablation:
        run_ablation(study, a, out)
    elif a.unlabelled:
        run_unlabelled(study, a, out)
    else:
        run_baseline(study, root, a, out)
    peak1 = matmul_peak_gflops()
    out["seconds"]["total"] = time.perf_counter() - t_all
    out["matmul_peak_gflops"] = [round(peak0, 1), round(peak1, 1)]
    print(f"total {out['seconds']['total']:.0f} s; float32 matmul peak {peak0:.1f} GFLOP/s at the start, "
          f"{peak1:.1f} at the end ({torch.get_num_threads()} torch threads; bnsae.timing.matmul_peak_gflops)")
    if a.compare_with:
        other = json.loads(Path(a.compare_with).read_text())
        out["compared_with"] = {"file": a.compare_with, "differences": compare(out, other)}
        print(f"this run minus {a.compare_with}:")
        for r in out["compared_with"]["differences"]:
            print(f"  {r['part']}: {r['a']} - {r['b']} {r['metric']}: {r['estimate']:+.2f} points "
                  f"[{r['low']:+.2f}, {r['high']:+.2f}] over {r['units']} images, {r['repeats']} repeats: "
                  f"{r['decision']}")
    Path(a.out).write_text(json.dumps(out, indent=1, default=_json_default) + "\n")
    print(f"wrote {a.out}")
    return out


def _json_default(o):
    if isinstance(o, (np.integer, np.floating, np.bool_)):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(type(o))


if __name__ == "__main__":
    main()
