"""REPORT.md: our results beside the paper's, with verdicts computed from the numbers.

Reads what the notebooks saved through :mod:`bnsae.artifacts` (``tables/*.csv``,
``figures/*.png``, ``facts/*.json``) and writes one Markdown page. Every number
in it comes from those files; the paper's figures appear only in their own
columns. A section whose inputs are missing says so instead of guessing. The paper's
figures and the verdict sentences come from :mod:`bnsae.paper` (``report.table1_verdict``
and the other verdicts are its functions, imported here).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from .cache import atomic_write_text
from .timing import REFERENCE_PEAK_GFLOPS, at_reference
from .modern.report import report_section as modern_section
from .experiments.claims import DOES_NOT, NOT_SIGNIFICANT, REPRODUCES, format_cell
from .paper import (LENZ_DETECTION_RECALLED, LENZ_TRAIN_IMAGES_PER_FOLD, PAPER_ABLATION_DROP_PP,
                    PAPER_GAIN_PP, PAPER_TIME_RATIO, fig7_verdict, fig8_verdict, iou_counts, iou_verdict,
                    table1_verdict, table3_verdict)


def _table(out: Path, name: str) -> pd.DataFrame | None:
    p = out / "tables" / f"{name}.csv"
    return pd.read_csv(p) if p.exists() else None


def _md(out: Path, name: str) -> str:
    p = out / "tables" / f"{name}.md"
    return p.read_text().strip() if p.exists() else f"*(table `{name}` was not produced in this run)*"


def _facts(out: Path, name: str) -> dict | None:
    p = out / "facts" / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def _figs(out: Path, prefix: str) -> str:
    figs = sorted((out / "figures").glob(f"{prefix}*.png"))
    if not figs:
        return f"*(no figure `{prefix}*` in this run)*"
    return "\n\n".join(f"![{f.stem}](figures/{f.name})" for f in figs)


def _detection_text(det: dict | None) -> str:
    """Detection accuracy per detector and method, and where it stands against Lenz et al."""
    if not det:
        return "Detection accuracy was not computed."
    split, folds = det.get("split", "image"), det.get("folds")
    lenz = 100 * det.get("lenz_recalled", LENZ_DETECTION_RECALLED.get(split, np.nan))
    by = det.get("by_detector") or {det.get("detector", "paper"): {m: {"top1": v} for m, v in det["accuracy"].items()}}
    names = {"mined": "search-trained evaluator (labelled rectangles + mined search windows)",
             "paper": "paper protocol (labelled rectangles only)"}
    lines = [f"Detection accuracy ({folds}-fold {split}-wise; top-1 = the top-ranked window passes the "
             f"rectangle metric; ceiling = some candidate does), mean ± std over folds:", ""]
    for d, ms in by.items():
        cells = []
        for m, v in ms.items():
            c = f"{m} {100 * v['top1'][0]:.1f} ± {100 * v['top1'][1]:.1f}%"
            if "top5" in v:
                c += f" (top-5 {100 * v['top5'][0]:.1f}%, ceiling {100 * v['oracle'][0]:.1f}%)"
            cells.append(c)
        lines.append(f"- {names.get(d, d)}: " + "; ".join(cells) + ".")
    best = max(((v["top1"][0], d) for d, ms in by.items() for m, v in ms.items() if m == "sae+bnsae"),
               default=None)
    if best is not None:
        word = "above" if 100 * best[0] > lenz else "below"
        lines += ["", f"Against Lenz et al. ({lenz:.1f}% {split}-wise on real Cornell with {LENZ_TRAIN_IMAGES_PER_FOLD} "
                      f"training images a fold, recalled): SAE+BN-SAE's best top-1 here is {100 * best[0]:.1f}% "
                      f"({best[1]} detector), {word} it. What separates the two detectors is what the evaluator "
                      f"was trained on: the labelled rectangles are hand-drawn near misses, while the search "
                      f"shows it thousands of windows on the table and on edges; ranking on the logit margin "
                      f"(not a saturated probability) and the band candidate rule apply to both."]
    return "\n".join(lines)


def _lock_line(lock: dict | None) -> str:
    if not lock or not lock.get("sha256"):
        return f"lock: {(lock or {}).get('note', 'not recorded')}."
    match = ("every installed version matches it" if not lock["differ"] else
             f"{len(lock['differ'])} installed versions differ: {', '.join(lock['differ'][:8])}"
             + (" ..." if len(lock["differ"]) > 8 else ""))
    return f"lock `{lock['file']}` sha256 `{lock['sha256'][:16]}…` ({lock['packages']} packages; {match})."


# --------------------------------------------------------------------------- the claims table
CLAIM_ROWS = [   # (key, the paper's claim) in the order of the claims table
    ("table1_order", "Table I order: SAE+BN-SAE on top (margin over the best other method, points)"),
    ("table1_gain", f"Table I gain over the two-layer SAE (paper {PAPER_GAIN_PP:+.2f} points)"),
    ("fig3_mostly_small", 'Fig. 3: filtered features "mostly small" (share of outputs < 0.1, > 0.5)'),
    ("fig7_sparser", "Fig. 7: BN-SAE layer sparser (share < 0.05, BN-SAE minus SAE)"),
    ("fig8_always_higher", 'Fig. 8: test accuracy "always higher" than the two-layer SAE (share of iterations)'),
    ("fig8_above_half", 'Fig. 8: "above 50% in a few iterations" (first iteration)'),
    ("table3_gap", f"Table III gap over two BN-SAE layers (paper {PAPER_ABLATION_DROP_PP:+.2f} points)"),
    ("table3_time_ratio", f"Table III training-time ratio (paper {PAPER_TIME_RATIO:.2f}; > 1 claimed)"),
    ("table2_iou", "Table II: top-1 IoU above the two-layer SAE's (objects won)"),
    ("table4_iou", "Table IV: top-1 IoU above two BN-SAE layers' (objects won)"),
]
SHORT = {"table1_order": "Table I order", "table1_gain": "Table I gain", "fig3_mostly_small": 'Fig. 3 "mostly small"',
         "fig7_sparser": "Fig. 7 sparser", "fig8_always_higher": 'Fig. 8 "always higher"',
         "fig8_above_half": 'Fig. 8 "above 50% in a few iterations"', "table3_gap": "Table III gap",
         "table3_time_ratio": "Table III time ratio", "table2_iou": "Table II IoU", "table4_iou": "Table IV IoU"}
CLAIM_FACTS = ("claims_table1", "claims_table3", "claims_fig3", "claims_fig7", "claims_fig8")


def _claim_cells(out: Path) -> dict:
    """``{protocol: {reading: {claim: cell}}}`` from the notebooks' ``facts/claims_*.json``."""
    cells: dict = {}
    for name in CLAIM_FACTS:
        f = _facts(out, name) or {}
        for proto, per in f.items():
            if not isinstance(per, dict):
                continue
            for reading, cs in per.items():
                cells.setdefault(proto, {}).setdefault(reading, {}).update(cs)
    return cells


def detection_claims(out: Path) -> dict:
    """Tables II/IV cells per reading, from what the report has for detection (re-point after issue 8).

    Detection scores only the literal reading's ``sae+bnsae``; the other readings get a note.
    """
    res = {}
    for key, table, other in (("table2_iou", "table2_iou", "sae-reg"), ("table4_iou", "table4_iou", "bnsae+bnsae")):
        t = _table(out, table)
        if t is None or "sae+bnsae" not in t or other not in t:
            res[key] = {"note": "not computed in this run"}
            continue
        t, wins, _ = iou_counts(t, "sae+bnsae", other)
        res[key] = {"note": f"{wins} of {len(t)} objects (no interval: one top-1 per object): "
                            f"{REPRODUCES if len(t) and wins == len(t) else DOES_NOT}"}
    return res


def _fmt(c: dict | None) -> str:
    if not c:
        return "n/a"
    if "note_interval" in c:
        e = c["estimate"]
        num = "none" if e != e else (f"{e:.0f}" if c.get("unit") == "iteration" else f"{e:.2f}")
        return f"{num} ({c['note_interval']}): {c['verdict']}"
    return format_cell(c)


def claims_section(out: Path) -> str:
    """One claims table per protocol (rows: the paper's claims; columns: readings) and the closing note."""
    cells = _claim_cells(out)
    if not cells:
        return "*(no claims were computed in this run)*"
    det = detection_claims(out)
    readings = list(dict.fromkeys(r for per in cells.values() for r in per))
    parts = []
    score: dict = {r: {} for r in readings}
    for proto, per in cells.items():
        lines = ["| claim | " + " | ".join(readings) + " |", "|---|" + "---|" * len(readings)]
        for key, text in CLAIM_ROWS:
            row = []
            for r in readings:
                c = per.get(r, {}).get(key)
                if key in det and c is None:
                    txt = det[key]["note"] if r == "literal" else "not run (detection scores the literal reading)"
                    if proto != "paper split":
                        txt = "see the paper-split table"
                else:
                    txt = _fmt(c) if c is not None else ("see the paper-split table" if proto != "paper split"
                                                          else "n/a")
                if c is not None:
                    score[r].setdefault(key, []).append(c["verdict"])
                elif key in det and r == "literal" and proto == "paper split":
                    score[r].setdefault(key, []).append(REPRODUCES if det[key]["note"].endswith(REPRODUCES)
                                                        else DOES_NOT)
                row.append(txt)
            lines.append(f"| {text} | " + " | ".join(row) + " |")
        parts.append(f"**Protocol: {proto}.** Each cell: our number [95% interval], the share of bootstrap "
                     f"resamples on the claimed side, and the verdict the interval gives.\n\n" + "\n".join(lines))
    parts.append(_closing_note(score))
    return "\n\n".join(parts)


def _closing_note(score: dict) -> str:
    lines = ["**Which readings reproduce which claims.**"]
    best, best_key = None, None
    for r, per in score.items():
        rep = sorted(k for k, v in per.items() if v and all(w == REPRODUCES for w in v))
        same = sorted(k for k, v in per.items() if v and k not in rep and all(w in (REPRODUCES, NOT_SIGNIFICANT)
                                                                               for w in v))
        lines.append(f"- `{r}`: reproduces {', '.join(SHORT[k] for k in rep) or 'none'}"
                     + (f"; same direction, not significant: {', '.join(SHORT[k] for k in same)}" if same else "") + ".")
        k = (len(rep), len(same))
        if best_key is None or k > best_key:
            best, best_key = r, k
    if best is not None:
        lines.append(f"\nThe reading that reproduces the most claims here is `{best}` ({best_key[0]} reproduced, "
                     f"{best_key[1]} more in the same direction without significance); a claim counts as "
                     "reproduced only when its interval (every protocol it was scored on) lies on the claimed side.")
    return "\n".join(lines)




def _reference_scale(peak: float | None) -> float | None:
    """Seconds here -> seconds on the reference machine: ``peak`` (GFLOP/s, measured here) over
    :data:`REFERENCE_PEAK_GFLOPS` (:func:`bnsae.timing.at_reference` of one second; None without a
    measurement)."""
    return at_reference(1.0, peak) if peak else None


def _scaled(seconds: float, ref: float | None) -> str:
    return f"{seconds * ref:.1f}" if ref is not None else "n/a"


def reference_seconds(facts: dict) -> tuple[list, float | None]:
    """Each step's seconds at the reference peak (its seconds times the mean of the peaks measured
    just before and just after it, over :data:`REFERENCE_PEAK_GFLOPS`; None where not measured), and
    the run's: the steps' sum plus the time outside them scaled by the first peak."""
    steps = facts["steps"]
    per = [s["seconds"] * r if (r := _reference_scale(s.get("peak_gflops"))) is not None else None for s in steps]
    first = _reference_scale((facts.get("matmul_peak_gflops") or {}).get("start"))
    if any(v is None for v in per) or first is None:
        return per, None
    outside = max(facts["wall_seconds"] - sum(s["seconds"] for s in steps), 0.0)
    return per, float(sum(per) + outside * first)


def _peak_line(peak: dict | None) -> str:
    if not peak:
        return "Matmul peak: not measured in this run."
    return (f"Matmul peak (float32, {peak['n']}x{peak['n']}, `timing.matmul_peak_gflops`), measured before the "
            f"first step and after each: {peak['start']:.0f} GFLOP/s at the start, {peak['end']:.0f} at the end; "
            f"each step's seconds scale by the mean of the two around it over {REFERENCE_PEAK_GFLOPS:g} (a shared "
            f"machine's peak follows its load).")


def _steps_table(facts: dict) -> str:
    per, _ = reference_seconds(facts)
    rows = [f"| {s['step']} | {s['seconds']:.1f} | "
            + (f"{s['peak_gflops']:.0f}" if s.get("peak_gflops") else "n/a")
            + f" | {'n/a' if v is None else f'{v:.1f}'} |" for s, v in zip(facts["steps"], per)]
    return "\n".join([f"| step | seconds | peak GFLOP/s | seconds at {REFERENCE_PEAK_GFLOPS:g} GFLOP/s |",
                      "|---|---|---|---|", *rows])


def write_report(out: Path, facts: dict) -> Path:
    out = Path(out)
    t1 = _table(out, "table1_recognition")
    t3 = _table(out, "table3_ablation")
    t2 = _table(out, "table2_iou")
    t4 = _table(out, "table4_iou")
    det = _facts(out, "detection")
    peak = facts.get("matmul_peak_gflops")
    _, wall_ref = reference_seconds(facts)
    lr = facts["load_report"]
    det_line = _detection_text(det)
    text = f"""# bnsae reproduction report

Shao et al., "Batch Normalization Masked Sparse Autoencoder for Robotic Grasping Detection", reproduced
on **{facts['data']}** with the **{facts['profile']}** profile. Every number below was computed in this
run (or read from its cache); the paper's numbers are in their own columns.

## Run facts

- Data: {facts['data']}; load report: {lr['images']} images, {lr['objects']} objects, {lr['positive']} positive
  and {lr['negative']} negative usable rectangles, {lr['dropped_nan']} dropped for NaN vertices,
  {lr['no_depth']} images without depth, {lr['empty_files']} empty rectangle files.
- Split: {facts['split']}; seeds {facts['seeds']}.
- Versions: {', '.join(f'{k} {v}' for k, v in facts['versions'].items())}; bnsae {facts['bnsae']};
  {_lock_line(facts.get('lock'))}
- Device: {facts['device']}, {facts['threads']} threads ({facts['cpu']}).
- Wall time: {facts['wall_seconds']:.1f} s in all ({'n/a' if wall_ref is None else f'{wall_ref:.1f}'} s at the
  reference peak). {_peak_line(peak)}

{_steps_table(facts)}

## The paper's claims, per reading of the BN mask

The BN mask of eqs. (5)-(10) is read four ways (`bnsae.models.READINGS`, notebook 04): `literal`
(h2 = sigm(M * a), M = sigm(BN(a)); plain `sae+bnsae`), `gate` (h2 = M * sigm(a)), `input-mask`
(M = sigm(BN(h1)), Algorithm 1 step 3) and `input-filter` (h2 = sigm(W2 (M * h1) + b2)). Accuracy
differences: paired bootstrap over images, seeds averaged inside each resample; time ratio: bootstrap
over the paired training runs; Fig. 3/7 shares: bootstrap over test cases. "reproduces": the 95%
interval lies on the claimed side; "same direction, not significant": only the estimate does; "does not
reproduce": the estimate is on the other side.

{claims_section(out)}

## Table I: recognition accuracy

{_md(out, 'table1_recognition')}

{table1_verdict(t1)}

## Table II and Figs. 5, 6: detection

{det_line}

{_md(out, 'table2_iou')}

{iou_verdict(t2, 'sae+bnsae', 'sae-reg', 'Table II')}

{_figs(out, 'fig5')}

{_figs(out, 'fig6')}

## Table III: two BN-SAE layers

{_md(out, 'table3_ablation')}

{table3_verdict(t3)}

## Table IV and Fig. 9: detection with two BN-SAE layers

{_md(out, 'table4_iou')}

{iou_verdict(t4, 'sae+bnsae', 'bnsae+bnsae', 'Table IV')}

{_figs(out, 'fig9')}

{modern_section(out, REFERENCE_PEAK_GFLOPS)}

## Fig. 3: the BN mask

{_figs(out, 'fig3')}

{_md(out, 'fig3_mask_stats')}

Mask threshold sweep (entries of M below tau set to 0):

{_md(out, 'mask_threshold_curve')}

## Fig. 7: sparsity of layer 2

{_figs(out, 'fig7')}

{_md(out, 'fig7_sparsity_summary')}

{fig7_verdict(_facts(out, 'fig7'))}

## Fig. 8: learning curves

{_figs(out, 'fig8')}

{_md(out, 'fig8_final_accuracy')}

{fig8_verdict(_facts(out, 'fig8'))}

## The data

{_md(out, 'data_summary')}

{_md(out, 'data_synthetic_vs_real')}

Separability check (test accuracy, %):

{_md(out, 'data_separability')}

{_figs(out, 'data_')}
"""
    path = out / "REPORT.md"
    atomic_write_text(path, text)
    return path
