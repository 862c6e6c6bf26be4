"""REPORT.md's section "Against a modern detector": BN-SAE beside GR-ConvNet and GG-CNN.

Reads the facts notebook 09 saves (``facts/modern.json``, :func:`bnsae.artifacts.save_facts`
of :func:`bnsae.modern.compare.comparison_facts`) and the committed results of
``benchmarks/modern.py`` (the full training budget on all five folds, which the main job
cannot afford: :mod:`bnsae.modern.settings`), and writes the section's Markdown for each: the
four methods side by side under both crop protocols, the paired top-1 gaps against
``sae+bnsae`` with their intervals, the learning curve and where it turns, seconds per image
as measured and at a reference matmul peak, and the published full-Cornell figures as the
reference column. Every number comes from the facts; a missing file gives one line saying so.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from .compare import FLAT_BLOCK, benchmark_facts, curve_flatness, label, load_benchmark

CROP_NAMES = {"object": "object crop (background subtraction; no ground truth)",
              "gt": "ground-truth crop (the release's; told where the object is)",
              "search": "Lenz's search in the object mask"}


def _pct(mean, std) -> str:
    return f"{100 * mean:.1f} ± {100 * std:.1f}"


def _scale(peak: dict | None, reference_peak: float | None) -> float | None:
    vals = [v for v in ((peak or {}).get("start"), (peak or {}).get("end")) if v]
    if not vals or not reference_peak:
        return None
    return sum(vals) / len(vals) / reference_peak


def _table(facts: dict, scale: float | None) -> str:
    pub = facts.get("published", {})
    head = ("| method | crop | folds | train images / fold | top-1 % | top-5 % | ceiling % | s / image | "
            "s / image at the reference peak | published, full Cornell % |\n|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in facts["rows"]:
        p = (pub.get(r["method"]) or {}).get(r["split"])
        scaled = "n/a" if scale is None else f"{r['seconds_per_image'] * scale:.3f}"
        published = "" if p is None else f"{100 * p:.1f}"
        lines.append(f"| `{r['method']}` | {CROP_NAMES.get(r['crop'], r['crop'])} | {r['folds']} of {r['of_folds']} | "
                     f"{r['trained_images_per_fold']:.1f} | {_pct(r['accuracy_mean'], r['accuracy_std'])} | "
                     f"{_pct(r['top5_mean'], r['top5_std'])} | {_pct(r['oracle_mean'], r['oracle_std'])} | "
                     f"{r['seconds_per_image']:.3f} | "
                     f"{scaled} | {published} |")
    return "\n".join(lines)


def _gaps(gaps) -> str:
    if not gaps:
        return "*(no paired gap: `sae+bnsae` or the networks were not run)*"
    lines = ["| top-1 gap a - b (points) | estimate | 95% paired interval over images | images | reading |",
             "|---|---|---|---|---|"]
    for g in gaps:
        lines.append(f"| `{g['a']}` - `{g['b']}` | {g['estimate']:+.1f} | [{g['low']:+.1f}, {g['high']:+.1f}] | "
                     f"{g['units']} | {g['verdict']} |")
    return "\n".join(lines)


def _curve(facts: dict) -> str:
    rows = facts.get("curve_rows") or []
    if not rows:
        return "The learning curve was not computed in this run."
    lines = ["| method | train images / fold | top-1 % | folds |", "|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["method"], r["trained_images_per_fold"])):
        lines.append(f"| `{r['method']}` | {r['trained_images_per_fold']:.1f} | "
                     f"{_pct(r['accuracy_mean'], r['accuracy_std'])} | {r['folds']} of {r['of_folds']} |")
    return "\n".join(lines) + "\n\n" + _gaps(facts.get("curve_gaps"))


def _per_fold(values) -> str:
    return ", ".join("n/a" if math.isnan(v) else f"{v:+.0f}%" for v in values) or "n/a"


def flatness_line(rows) -> str:
    """Per network row, how much its validation curves still fall at the end (per fold)."""
    nets = [r for r in rows if r.get("val_curve")]
    if not nets:
        return ""
    return (f"Validation loss at the end of training, the mean of the last {FLAT_BLOCK} epochs against the "
            f"{FLAT_BLOCK} before, per fold (negative: still falling; n/a: fewer than {2 * FLAT_BLOCK} epochs): "
            + "; ".join(f"`{label(r)}` {_per_fold(curve_flatness(c) for c in r['val_curve'])}" for r in nets) + ".")


def _gap_words(g) -> str:
    return "n/a" if not g else f"{g['estimate']:+.1f} [{g['low']:+.1f}, {g['high']:+.1f}], {g['verdict']}"


def _check_epochs(part: dict) -> str:
    crops = (f" ({part['train_crops']:,} crops, the release's / {part['release_ratio']:.0f})"
             if part.get("train_crops") else "")
    return f"{part['epochs']}{crops}" + (", the budget" if part["budget"] else "")


def budget_check_table(checks) -> str:
    if not checks:
        return ""
    lines = ["Budget check: the same rows trained for other epochs than the budget's (`@EPOCHS` steps), on "
             "the folds both ran. Where the longer training's top-1 gap lies above zero the shorter one is too "
             "short; inside the noise the sample does not resolve it, and the end of the longer training's "
             "validation curves says whether it still improved.", "",
             "| row | epochs | top-1 % | end of the validation curves, per fold | longer - shorter (points) "
             "| 95% paired interval | reading | longer - `sae+bnsae` (points) [95% paired interval] |",
             "|---|---|---|---|---|---|---|---|"]
    for c in checks:
        g, short, long = c["gap"], c["short"], c["long"]
        folds = "+".join(str(f) for f in c["folds"])
        lines.append(f"| `{c['label']}`, folds {folds} | {_check_epochs(short)} | "
                     f"{_pct(short['top1'], short['top1_std'])} | {_per_fold(short['flatness'])} | | | | |")
        lines.append(f"| the same, longer | {_check_epochs(long)} | {_pct(long['top1'], long['top1_std'])} | "
                     f"{_per_fold(long['flatness'])} | {g['estimate']:+.1f} | [{g['low']:+.1f}, {g['high']:+.1f}] | "
                     f"{g['verdict']} | {_gap_words(c.get('gap_to_bnsae'))} |")
    return "\n".join(lines)


def _block(facts: dict, reference_peak: float | None, curve: bool = True) -> str:
    """The table, the paired gaps and (``curve``) the learning curve and its sentence of one set
    of facts."""
    peak = facts.get("matmul_peak_gflops") or {}
    scale = _scale(peak, reference_peak)
    peak_line = (f"Matmul peak around these runs: {peak['start']:.0f} to {peak['end']:.0f} GFLOP/s"
                 if peak.get("start") else "Matmul peak: not measured")
    return f"""Data: {facts.get('data', 'n/a')}. Training budget: {facts.get('budget', 'n/a')}.

{_table(facts, scale)}

{peak_line}; scaled seconds = seconds x the mean peak / {reference_peak or 'n/a'} GFLOP/s.

Paired top-1 gaps against `sae+bnsae` (bootstrap over the images both were tested on):

{_gaps(facts.get('gaps'))}""" + "".join(f"\n\n{x}" for x in (flatness_line(facts["rows"]),
                                                               budget_check_table(facts.get("budget_check"))) if x) \
        + ("" if not curve else f"""

Learning curve: each fold's training images subsampled to the same subset for every method,
tested on the fold's held-out images.

{_curve(facts)}

{facts.get('turn', '')}""")


def _speed(sp: dict | None, reference_peak: float | None) -> str:
    if not sp:
        return "Seconds per image in one run: not measured."
    scale = _scale(sp.get("matmul_peak_gflops"), reference_peak)
    at = "" if scale is None else " (at the reference peak: " + ", ".join(
        f"{m} {v * scale:.3f} s" for m, v in sp["seconds_per_image"].items()) + ")"
    peak = sp["matmul_peak_gflops"]
    return (f"Seconds per image in one run (`{sp.get('command', 'benchmarks/modern.py')}`: {sp['images']} held-out "
            f"images, each the fastest of {sp['repeats']}, the median; matmul peak {peak['start']:.0f} -> "
            f"{peak['end']:.0f} GFLOP/s): " + ", ".join(f"{m} {v:.3f} s" for m, v in sp["seconds_per_image"].items())
            + at + ".")


def report_section(out, reference_peak: float | None = None, benchmark=None) -> str:
    """The Markdown of the section (module docstring): the comparison notebook 09 ran
    (``out/facts/modern.json``) and the full-budget five folds of ``benchmarks/modern.py``
    (``benchmark``: its JSON's path, default :data:`bnsae.modern.compare.BENCHMARK`).
    ``reference_peak``: GFLOP/s of the reference machine (``bnsae.report.REFERENCE_PEAK_GFLOPS``);
    with the runs' peak it gives the scaled seconds column."""
    path = Path(out) / "facts" / "modern.json"
    run = (_block(json.loads(path.read_text()), reference_peak) if path.exists()
           else "*(notebook 09's comparison with GR-ConvNet and GG-CNN was not run)*")
    stored = load_benchmark(benchmark)
    if stored is None:
        bench = "*(benchmarks/modern.json is not at hand: run `benchmarks/modern.py` in a checkout)*"
    else:
        facts = {split: benchmark_facts(stored, split) for split in ("object", "image")}
        parts = [f"**{split.capitalize()}-wise folds.** "
                 + _block(bf, reference_peak, curve=any(r["train_images_asked"] for r in bf["curve_rows"]))
                 for split, bf in facts.items() if bf["rows"]]
        cmds = "; ".join(f"`{c}`" for c in sorted({c for bf in facts.values() for c in bf["commands"]})) or "n/a"
        bench = "\n\n".join(parts + [_speed(facts["object"]["speed"], reference_peak), f"Commands: {cmds}."])
    return f"""## Against a modern detector

GR-ConvNet (Kumra et al., IROS 2020) and GG-CNN (Morrison et al., RSS 2018), implemented in
`bnsae.modern` from their papers, on the same images, folds and rectangle metric as BN-SAE
(docs/modern.md). Headline: the object crop, found by background subtraction as BN-SAE's search
finds its region; the ground-truth crop is what the GR-ConvNet release does at test time too,
given to compare with the published figures (measured on all 885 images). Top-1, top-5 and
ceiling (some grasp kept passes the metric): mean ± std over folds.

### The full budget on every fold (`benchmarks/modern.json`, committed with the code)

{bench}

### In this run (notebook 09)

{run}
"""
