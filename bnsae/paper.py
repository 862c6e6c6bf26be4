"""The paper's reported figures (and Lenz et al.'s), and the verdicts that read ours against them.

One home for every number this project compares with: Shao et al.'s Tables I-IV and the
claims of their Sec. IV, Lenz et al.'s detection accuracy (recalled, docs/method.md s.1), and
the paper's object names matched to Cornell's. :data:`SOURCES` names where each constant comes
from (table, figure, section; "recalled" where the figure was not re-read from a primary
source). Jiang et al.'s figures enter only through Shao et al.'s Table I (rows ``jiang`` and
``jiang+fpfh``, read from the paper); their rectangle metric lives in :mod:`bnsae.metrics`.

The verdict functions turn our tables and facts (what the notebooks save through
:mod:`bnsae.artifacts`) into sentences beside the paper's figures; :mod:`bnsae.report` and the
notebooks call them, so each comparison is computed in one place. The interval-based claim
verdicts (paired bootstrap) are :mod:`bnsae.experiments.claims`.

This module imports nothing from ``bnsae`` (any module may import it) and not pandas (the
verdicts only call methods of the tables they are given).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:                      # annotations only: the verdicts call DataFrame methods
    import pandas as pd

# --------------------------------------------------------------------------- Shao et al.
PAPER_TABLE1 = {            # Table I (%), Sec. IV-A; the jiang rows are Jiang et al. [4] and + FPFH [1]
    "chance": 50.0, "jiang": 84.7, "jiang+fpfh": 89.6,
    "sae-l1": 93.7, "sae-reg": 93.7, "sae+bnsae": 95.51,
}
PAPER_TABLE3 = {            # Table III, Sec. IV-C: accuracy (%), training time (s)
    "bnsae+bnsae": (87.10, 215.0), "sae+bnsae": (95.51, 542.0),
}
PAPER_GAIN_PP = PAPER_TABLE1["sae+bnsae"] - PAPER_TABLE1["sae-reg"]               # +1.81 points
PAPER_TABLE1_MARGIN_PP = PAPER_TABLE1["sae+bnsae"] - max(                          # +1.81: over the best other row
    v for k, v in PAPER_TABLE1.items() if k != "sae+bnsae")
PAPER_GROUP_REG_GAIN_PP = PAPER_TABLE1["sae-reg"] - PAPER_TABLE1["sae-l1"]         # 0.00 points
PAPER_ABLATION_DROP_PP = PAPER_TABLE3["sae+bnsae"][0] - PAPER_TABLE3["bnsae+bnsae"][0]   # 8.41 points
PAPER_TIME_RATIO = PAPER_TABLE3["sae+bnsae"][1] / PAPER_TABLE3["bnsae+bnsae"][1]       # 2.52
PAPER_CLAIMS = {            # the paper's figure for each claim key of bnsae.experiments.claims
    "table1_gain": PAPER_GAIN_PP, "table1_order": PAPER_TABLE1_MARGIN_PP,
    "table3_gap": PAPER_ABLATION_DROP_PP, "table3_time_ratio": PAPER_TIME_RATIO,
}

# Table II (%), Sec. IV-A: two-layer SAE / SAE + BN-SAE
PAPER_TABLE_II = {
    "Banana": {"sae-reg": 31.24, "sae+bnsae": 49.07},
    "Shovel": {"sae-reg": 26.88, "sae+bnsae": 58.46},
    "Shoe": {"sae-reg": 12.89, "sae+bnsae": 50.52},
    "Brush": {"sae-reg": 25.42, "sae+bnsae": 33.81},
    "Bottle": {"sae-reg": 48.32, "sae+bnsae": 63.72},
    "Bulb": {"sae-reg": 51.78, "sae+bnsae": 53.65},
}
# Table IV (%), Sec. IV-C: two BN-SAE layers / SAE + BN-SAE
PAPER_TABLE_IV = {
    "Banana": {"bnsae+bnsae": 19.43, "sae+bnsae": 49.07},
    "Shovel": {"bnsae+bnsae": 0.0, "sae+bnsae": 58.46},
    "Shoe": {"bnsae+bnsae": 18.89, "sae+bnsae": 50.52},
}
PAPER_TABLES = {"II": PAPER_TABLE_II, "IV": PAPER_TABLE_IV}
PAPER_IOU_ACCEPTABLE_PCT = 25     # Sec. IV: "When IoU > 25%, the result is considered acceptable"
PAPER_TABLE2_IOU_FLOOR_PCT = 33   # Sec. IV-A: SAE + BN-SAE's Table II IoUs "are always higher than 33%"

# The objects named in the paper's Tables II and IV -> the z.txt names averaged for each.
# "Shovel" and "Bottle" are not real Cornell names: Spatula / Large_Spoon and
# Paint_Bottle / Spices_Bottle are this project's reading; the synthetic twin names
# its families Shovel, Bottle, Light_Bulb, ... so both kinds of data match.
PAPER_OBJECTS = {
    "Banana": ("Banana",),
    "Shovel": ("Shovel", "Spatula", "Large_Spoon"),
    "Shoe": ("Shoe",),
    "Brush": ("Brush", "Hair_Brush"),
    "Bottle": ("Bottle", "Paint_Bottle", "Spices_Bottle"),
    "Bulb": ("Light_Bulb",),
}

# --------------------------------------------------------------------------- Lenz et al.
# Detection accuracy on real Cornell, 5-fold (recalled, docs/method.md s.1)
LENZ_DETECTION_RECALLED = {"image": 0.739, "object": 0.756}
LENZ_TRAIN_IMAGES_PER_FOLD = "about 700"   # 4/5 of Cornell's 885 images (what Lenz's figures were trained on)
LENZ_TRAIN_IMAGES = 0.8 * 885              # the same, as a number (5-fold: four folds train)

SOURCES = {
    "PAPER_TABLE1": "Shao et al., Table I (Sec. IV-A); the jiang rows are Jiang et al. [4] and + FPFH [1] "
                    "as Table I gives them",
    "PAPER_TABLE3": "Shao et al., Table III (Sec. IV-C)",
    "PAPER_GAIN_PP": "Shao et al., Table I: SAE+BN-SAE minus two-layer SAE, reg.",
    "PAPER_TABLE1_MARGIN_PP": "Shao et al., Table I: SAE+BN-SAE minus the best other row",
    "PAPER_GROUP_REG_GAIN_PP": "Shao et al., Table I: two-layer SAE, reg. minus two-layer SAE, L1",
    "PAPER_ABLATION_DROP_PP": "Shao et al., Table III and Sec. IV-C (\"dropped by 8.41%\")",
    "PAPER_TIME_RATIO": "Shao et al., Table III: training time SAE+BN-SAE / two BN-SAE",
    "PAPER_CLAIMS": "Shao et al., Tables I and III (the figures above, per claim)",
    "PAPER_TABLE_II": "Shao et al., Table II (Sec. IV-A, Fig. 6)",
    "PAPER_TABLE_IV": "Shao et al., Table IV (Sec. IV-C, Fig. 9)",
    "PAPER_TABLES": "Shao et al., Tables II and IV",
    "PAPER_IOU_ACCEPTABLE_PCT": "Shao et al., Sec. IV (IoU > 25% acceptable, after Jiang et al.)",
    "PAPER_TABLE2_IOU_FLOOR_PCT": "Shao et al., Sec. IV-A (Table II: \"always higher than 33%\")",
    "PAPER_OBJECTS": "Shao et al., Tables II and IV (object names); the Cornell z.txt names are this "
                     "project's reading",
    "LENZ_DETECTION_RECALLED": "Lenz et al., 5-fold detection accuracy on Cornell (recalled, docs/method.md s.1)",
    "LENZ_TRAIN_IMAGES_PER_FOLD": "Lenz et al., 5-fold cross-validation on Cornell's 885 images (recalled)",
    "LENZ_TRAIN_IMAGES": "Lenz et al., 5-fold cross-validation on Cornell's 885 images (recalled)",
}


# --------------------------------------------------------------------------- verdicts
def table1_verdict(t: pd.DataFrame | None) -> str:
    """Table I verdict: SAE+BN-SAE against the two-layer SAE (the paper's gain), shape alone, our
    accuracies against the paper's, and the methods this data could not run."""
    if t is None:
        return "Table I was not computed."
    t = t.set_index("method")
    lines = []
    if {"sae+bnsae", "sae-reg"} <= set(t.index):
        a, b = t.loc["sae+bnsae"], t.loc["sae-reg"]
        d = a["accuracy_%"] - b["accuracy_%"]
        spread = max(a["std_%"], b["std_%"])
        if d > spread and d > 0:
            lines.append(f"SAE+BN-SAE beats the two-layer SAE by {d:.2f} points (paper: {PAPER_GAIN_PP:+.2f}): the claim "
                         f"reproduces in direction on this data.")
        elif d > 0:
            lines.append(f"SAE+BN-SAE is ahead of the two-layer SAE by {d:.2f} points, within the seed spread "
                         f"({spread:.2f}): the paper's {PAPER_GAIN_PP:+.2f} points do **not** clearly reproduce.")
        else:
            lines.append(f"SAE+BN-SAE is {-d:.2f} points **behind** the two-layer SAE: the paper's claim does "
                         f"not reproduce on this data.")
        if "shape_hard_accuracy_%" in t:
            lines.append(f"On the shape-hard rectangles: SAE+BN-SAE {a['shape_hard_accuracy_%']:.2f}%, "
                         f"two-layer SAE {b['shape_hard_accuracy_%']:.2f}%.")
    if "shape" in t.index:
        lines.append(f"Rectangle shape alone scores {t.loc['shape', 'accuracy_%']:.2f}%: any method's margin "
                     "over it is what image content adds.")
    diffs = t["difference_pp"].dropna()
    if len(diffs):
        lines.append(f"Our accuracies differ from the paper's by {diffs.min():+.2f} to {diffs.max():+.2f} points "
                     "(paper numbers are on the full real Cornell set).")
    if "note" in t:
        missing = t["note"].fillna("").astype(str)
        missing = missing[missing.str.startswith("not available")]
        if len(missing):
            lines.append("Not checked on this data: " + "; ".join(f"{m} ({n})" for m, n in missing.items()) + ".")
    return " ".join(lines)


def table3_drop_and_ratio(t: pd.DataFrame) -> tuple[float, float]:
    """Table III's two figures from our table (rows ``method``): the accuracy drop of two BN-SAE
    layers (SAE+BN-SAE minus two BN-SAE, points) and the training-time ratio SAE+BN-SAE / two
    BN-SAE (the paper: :data:`PAPER_ABLATION_DROP_PP`, :data:`PAPER_TIME_RATIO`)."""
    t = t.set_index("method")
    drop = t.loc["sae+bnsae", "accuracy_%"] - t.loc["bnsae+bnsae", "accuracy_%"]
    ratio = t.loc["sae+bnsae", "train_seconds"] / t.loc["bnsae+bnsae", "train_seconds"]
    return drop, ratio


def table3_verdict(t: pd.DataFrame | None) -> str:
    """Table III verdict: the accuracy drop of two BN-SAE layers and the training-time ratio, each
    beside the paper's."""
    if t is None:
        return "Table III was not computed."
    drop, ratio = table3_drop_and_ratio(t)
    t = t.set_index("method")
    acc = ("reproduces (two BN-SAE layers lose accuracy)" if drop > 0 else
           "does **not** reproduce (two BN-SAE layers do not lose accuracy)")
    speed = ("trains faster, as in the paper" if ratio > 1 else "does **not** train faster here")
    return (f"Accuracy: {drop:+.2f} points for SAE+BN-SAE over two BN-SAE (paper {PAPER_ABLATION_DROP_PP:.2f}): "
            f"the drop {acc}. Time: SAE+BN-SAE / two BN-SAE = {ratio:.2f} (paper {PAPER_TIME_RATIO:.2f}); "
            f"the two-BN-SAE model {speed}. "
            f"Absolute times: ours {t.loc['sae+bnsae', 'train_seconds']:.1f} s and "
            f"{t.loc['bnsae+bnsae', 'train_seconds']:.1f} s against the paper's {PAPER_TABLE3['sae+bnsae'][1]:.0f} s "
            f"and {PAPER_TABLE3['bnsae+bnsae'][1]:.0f} s (other hardware).")


def fig7_verdict(f: dict | None) -> str:
    """Fig. 7 verdict from the sparsity facts: is the BN-SAE layer sparser than the plain SAE?"""
    if not f:
        return "Fig. 7 was not computed."
    word = "reproduces" if f["bnsae_sparser"] else "does **not** reproduce"
    return (f"Share of layer-2 activations below {f['threshold']}: BN-SAE {100 * f['share_below_bnsae']:.1f}%, "
            f"plain SAE {100 * f['share_below_sae']:.1f}%. The paper's 'BN-SAE is sparser' {word}.")


def fig8_verdict(f: dict | None) -> str:
    """Fig. 8 verdict: the share of supervised iterations at which SAE+BN-SAE is above the SAE."""
    if not f:
        return "Fig. 8 was not computed."
    s = f["share_iterations_bnsae_above"]
    word = "reproduces" if s >= 0.9 else ("partly reproduces" if s >= 0.5 else "does **not** reproduce")
    return (f"SAE+BN-SAE's test accuracy is above the two-layer SAE's at {100 * s:.0f}% of supervised "
            f"iterations (paper: at all of them): the claim {word}.")


def iou_counts(t: pd.DataFrame, ours: str, other: str) -> tuple[pd.DataFrame, int, int]:
    """Tables II / IV counted: the objects where both columns have a top-1 IoU (%), on how many
    ``ours`` is higher than ``other``, and on how many it is acceptable (above
    :data:`PAPER_IOU_ACCEPTABLE_PCT`)."""
    t = t.dropna(subset=[ours, other])
    return t, int((t[ours] > t[other]).sum()), int((t[ours] > PAPER_IOU_ACCEPTABLE_PCT).sum())


def iou_verdict(t: pd.DataFrame | None, ours: str, other: str, table: str) -> str:
    """Table II / IV verdict: on how many objects ``ours`` has the higher top-1 IoU than
    ``other`` and exceeds the rectangle metric's 25%; for Table IV also on how many ``other``
    (two BN-SAE layers) is at or below it, "unacceptable" in the paper's word."""
    if t is None or ours not in t or other not in t:
        return f"{table} was not computed."
    t, wins, good = iou_counts(t, ours, other)
    n = len(t)
    text = (f"{ours} has the higher top-1 IoU on {wins} of {n} objects; its IoU exceeds "
            f"{PAPER_IOU_ACCEPTABLE_PCT}% on {good} of {n}")
    if table == "Table IV":
        bad = int((t[other] <= PAPER_IOU_ACCEPTABLE_PCT).sum())
        text += (f", and {other}'s is at or below {PAPER_IOU_ACCEPTABLE_PCT}% on {bad} of {n} (paper: SAE+BN-SAE "
                 f"higher on all three objects shown, two BN-SAE layers' grasps unacceptable on all three)")
    else:
        text += f" (paper: higher on all, above {PAPER_TABLE2_IOU_FLOOR_PCT}%)"
    return text + f". Mean IoU {t[ours].mean():.1f}% vs {t[other].mean():.1f}%."


def against_paper(cell: dict, figure: float) -> str:
    """"consistent with" when the paper's ``figure`` lies in the interval ``[cell["low"],
    cell["high"]]`` of a :mod:`bnsae.experiments.claims` cell, else "differs from"."""
    return "consistent with" if cell["low"] <= figure <= cell["high"] else "differs from"


def _known(v) -> bool:
    return v is not None and not np.isnan(v)


def detection_verdict(summary: pd.DataFrame, t2: pd.DataFrame | None = None) -> str:
    """Where detection stands, in words computed from the results: top-1 per detector against
    Lenz et al.'s figure, and Table II's per-object comparison.

    ``summary``: one row per (method, detector) as
    :func:`bnsae.experiments.detection.detection_results` gives it; ``t2``: Table II with one
    column per method (:func:`bnsae.experiments.detection.iou_table`).
    """
    split = summary["split"].iloc[0]
    lenz = 100 * LENZ_DETECTION_RECALLED[split]
    lines = []
    for d, g in summary.groupby("detector", sort=False):
        accs = ", ".join(f"{m} {100 * a:.1f} ± {100 * s:.1f}% (top-5 {100 * t5:.1f}%, ceiling {100 * o:.1f}%)"
                         for m, a, s, t5, o in zip(g["method"], g["accuracy_mean"], g["accuracy_std"],
                                                   g["top5_mean"], g["oracle_mean"]))
        lines.append(f"{d} detector, {split}-wise {int(g['folds'].iloc[0])}-fold, {int(g['images'].iloc[0])} "
                     f"images searched: {accs}.")
    row = summary[(summary["method"] == "sae+bnsae")]
    if len(row):
        best = row.loc[row["accuracy_mean"].idxmax()]
        side = "above" if 100 * best.accuracy_mean > lenz else "below"
        n_train = best.get("train_images_per_fold", np.nan)
        n_train = f"{n_train:.0f}" if _known(n_train) else "?"
        lines.append(f"Best SAE+BN-SAE top-1: {100 * best.accuracy_mean:.1f}% ({best.detector} detector, "
                     f"{n_train} training images a fold), {side} Lenz et al.'s {lenz:.1f}% ({split}-wise, real "
                     f"Cornell, {LENZ_TRAIN_IMAGES_PER_FOLD} training images a fold; recalled).")
        by_det = row.set_index("detector")["accuracy_mean"]
        if {"mined", "paper"} <= set(by_det.index):
            gain = 100 * (by_det["mined"] - by_det["paper"])
            n = best.get("train_images_per_fold", np.nan)
            more = (f"about {LENZ_TRAIN_IMAGES / float(n):.0f} times the training images a fold"
                    if _known(n) and n > 0 else "more training images a fold")
            lines.append(
                "What differs from Lenz et al.'s search: it ranks on the logit margin (a float32 probability "
                "saturates at 1.0 and then candidate order decides), keeps windows whose middle band lies on "
                "the object (the ceiling above), and reranks its best windows by the mean margin over the "
                "patch, its two mirrors and its half turn; the search-trained evaluator is "
                f"{abs(gain):.1f} points {'above' if gain >= 0 else 'below'} the paper-protocol one trained "
                f"on labelled rectangles only. Lenz et al.'s figure had {more}, "
                "a network trained on labelled rectangles only and the coverage candidate rule.")
    if t2 is not None and {"sae+bnsae", "sae-reg"} <= set(t2.columns):
        ok, wins, good = iou_counts(t2, "sae+bnsae", "sae-reg")
        lines.append(f"Table II: SAE+BN-SAE's top-1 IoU is higher than the two-layer SAE's on {wins} of {len(ok)} "
                     f"objects and above {PAPER_IOU_ACCEPTABLE_PCT}% on {good} of {len(ok)} (paper: higher on all, "
                     f"above {PAPER_TABLE2_IOU_FLOOR_PCT}%).")
    return "\n".join(lines)
