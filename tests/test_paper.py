"""bnsae.paper: the reported figures with their sources, and the verdicts on hand-built tables."""
from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from bnsae import paper as P
from conftest import REPO, SHARED

PAPER_TEXT = SHARED / "paper" / "bn-sae-paper.txt"


def _constants():
    return sorted(n for n in vars(P) if n.isupper() and n not in ("SOURCES", "TYPE_CHECKING"))


# --------------------------------------------------------------------------- the figures and their sources
def test_every_constant_names_its_source():
    assert _constants() == sorted(P.SOURCES)
    for name, src in P.SOURCES.items():
        if name.startswith("PAPER_"):
            assert src.startswith("Shao et al."), name
            assert re.search(r"\b(Table|Tables|Fig\.|Sec\.)\s", src), f"{name}: no table, figure or section"
        else:
            assert name.startswith("LENZ_") and src.startswith("Lenz et al.") and "recalled" in src, name


def test_derived_figures_are_the_papers():
    assert P.PAPER_GAIN_PP == pytest.approx(1.81)                    # Table I: 95.51 - 93.7
    assert P.PAPER_TABLE1_MARGIN_PP == P.PAPER_GAIN_PP               # sae-reg is the best other row
    assert P.PAPER_GROUP_REG_GAIN_PP == 0.0                          # L1 and reg. both 93.7
    assert P.PAPER_ABLATION_DROP_PP == pytest.approx(8.41)           # Sec. IV-C: "dropped by 8.41%"
    assert f"{P.PAPER_TIME_RATIO:.2f}" == "2.52"                     # 542 s / 215 s
    assert P.PAPER_TABLES["II"]["Banana"]["sae+bnsae"] == P.PAPER_TABLES["IV"]["Banana"]["sae+bnsae"]
    assert set(P.PAPER_OBJECTS) == set(P.PAPER_TABLE_II) >= set(P.PAPER_TABLE_IV)
    assert min(v["sae+bnsae"] for v in P.PAPER_TABLE_II.values()) > P.PAPER_TABLE2_IOU_FLOOR_PCT
    assert all(v["bnsae+bnsae"] <= P.PAPER_IOU_ACCEPTABLE_PCT for v in P.PAPER_TABLE_IV.values())
    assert P.LENZ_TRAIN_IMAGES == pytest.approx(708) and P.LENZ_TRAIN_IMAGES_PER_FOLD == "about 700"


@pytest.mark.skipif(not PAPER_TEXT.exists(), reason="the paper's text is not beside the checkout")
def test_figures_match_the_papers_text():
    text = PAPER_TEXT.read_text()

    def pct(row):   # the percentages on the table row that starts with ``row``
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(row))
        return [float(v) for v in re.findall(r"(\d+(?:\.\d+)?)\s*%", line)]

    rows = {"chance": "1\tChance", "jiang": "2\tJiang", "jiang+fpfh": "3\tJiang", "sae-l1": "4\tTwo-layer",
            "sae-reg": "5\tTwo-layer", "sae+bnsae": "6\tProposed"}
    assert {m: pct(r)[0] for m, r in rows.items()} == P.PAPER_TABLE1
    table2 = text[text.index("TABLE II:"):text.index("TABLE III:")]
    for obj, v in P.PAPER_TABLE_II.items():
        assert re.search(rf"^{obj}\t{v['sae-reg']:.2f}%\t{v['sae+bnsae']:.2f}%$", table2, re.M), obj
    table4 = text[text.index("TABLE IV:"):]
    for obj, v in P.PAPER_TABLE_IV.items():
        other = "0" if v["bnsae+bnsae"] == 0 else f"{v['bnsae+bnsae']:.2f}%"
        assert re.search(rf"^{obj}\t{re.escape(other)}\t{v['sae+bnsae']:.2f}%$", table4, re.M), obj
    for label, key in (("Two BN-SAE", "bnsae+bnsae"), ("Proposed SAE+BN-SAE\t", "sae+bnsae")):
        acc, secs = P.PAPER_TABLE3[key]
        assert re.search(rf"^{re.escape(label.strip())}\t{acc:.2f}%\t{secs:.0f}$", text, re.M), key
    assert f"dropped by {P.PAPER_ABLATION_DROP_PP:.2f}%" in text
    assert f"IoU > {P.PAPER_IOU_ACCEPTABLE_PCT}\\%" in text and f"higher than {P.PAPER_TABLE2_IOU_FLOOR_PCT}%" in text


def test_old_homes_re_export_the_same_objects():
    from bnsae import report
    from bnsae.data import cornell
    from bnsae.data.twin import dataset as synth
    from bnsae.experiments import detection, recognition
    for name in ("PAPER_TABLE1", "PAPER_TABLE3", "PAPER_GAIN_PP", "PAPER_ABLATION_DROP_PP", "PAPER_TIME_RATIO"):
        assert getattr(recognition, name) is getattr(P, name), name
    for name in ("PAPER_TABLE_II", "PAPER_TABLE_IV", "PAPER_TABLES", "LENZ_DETECTION_RECALLED",
                 "LENZ_TRAIN_IMAGES_PER_FOLD", "detection_verdict"):
        assert getattr(detection, name) is getattr(P, name), name
    assert cornell.PAPER_OBJECTS is synth.PAPER_OBJECTS is detection.PAPER_OBJECT_NAMES is P.PAPER_OBJECTS
    for name in ("table1_verdict", "table3_verdict", "fig7_verdict", "fig8_verdict", "iou_verdict"):
        assert getattr(report, name) is getattr(P, name), name


def test_claims_table_rows_print_the_papers_figures():
    from bnsae.experiments import claims
    from bnsae.report import CLAIM_ROWS
    text = dict(CLAIM_ROWS)
    assert "(paper +1.81 points)" in text["table1_gain"] and "(paper +8.41 points)" in text["table3_gap"]
    assert "(paper 2.52; > 1 claimed)" in text["table3_time_ratio"]
    assert set(P.PAPER_CLAIMS) <= set(text)
    assert P.PAPER_CLAIMS["table1_order"] == P.PAPER_TABLE1["sae+bnsae"] - max(
        P.PAPER_TABLE1[o] for o in claims.TABLE1_OTHERS)


def test_the_module_is_a_leaf():
    """Any module may import bnsae.paper: it imports nothing from bnsae, and neither it nor the
    Cornell reader (which takes PAPER_OBJECTS from it) loads pandas."""
    code = ("import sys; import bnsae.paper, bnsae.data.cornell; "
            "assert 'pandas' not in sys.modules, 'pandas loaded'; "
            "assert not [m for m in sys.modules if m.startswith('bnsae.') and m not in "
            "('bnsae.paper', 'bnsae.data', 'bnsae.data.cornell', 'bnsae.config', 'bnsae.rectangles')], sorted(sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


# --------------------------------------------------------------------------- verdicts on hand-built tables
def _t1(ours, theirs, std=0.5):
    t = pd.DataFrame({"method": ["shape", "sae-reg", "sae+bnsae", "jiang+fpfh"],
                      "accuracy_%": [80.0, theirs, ours, np.nan], "std_%": [0.5, std, std, np.nan],
                      "shape_hard_accuracy_%": [0.0, 60.0, 58.0, np.nan],
                      "paper_%": [np.nan, 93.7, 95.51, 89.6],
                      "note": ["", "", "", "not available: no point clouds"]})
    return t.assign(difference_pp=t["accuracy_%"] - t["paper_%"])


def test_table1_verdict_branches():
    assert P.table1_verdict(None) == "Table I was not computed."
    v = P.table1_verdict(_t1(92.0, 90.0))
    assert "beats the two-layer SAE by 2.00 points (paper: +1.81)" in v and "reproduces in direction" in v
    assert "SAE+BN-SAE 58.00%, two-layer SAE 60.00%" in v and "Rectangle shape alone scores 80.00%" in v
    assert "differ from the paper's by -3.70 to -3.51 points" in v
    assert "Not checked on this data: jiang+fpfh (not available: no point clouds)." in v
    v = P.table1_verdict(_t1(90.3, 90.0, std=0.5))
    assert "ahead of the two-layer SAE by 0.30 points, within the seed spread (0.50)" in v
    assert "+1.81 points do **not** clearly reproduce" in v
    assert "1.00 points **behind**" in P.table1_verdict(_t1(89.0, 90.0))


def _t3(acc_two, secs_two, acc_ours=90.0, secs_ours=30.0):
    return pd.DataFrame({"method": ["bnsae+bnsae", "sae+bnsae"], "accuracy_%": [acc_two, acc_ours],
                         "train_seconds": [secs_two, secs_ours]})


def test_table3_drop_ratio_and_verdict():
    drop, ratio = P.table3_drop_and_ratio(_t3(85.0, 12.0))
    assert drop == 5.0 and ratio == 2.5
    v = P.table3_verdict(_t3(85.0, 12.0))
    assert v.startswith("Accuracy: +5.00 points for SAE+BN-SAE over two BN-SAE (paper 8.41): the drop reproduces")
    assert "= 2.50 (paper 2.52); the two-BN-SAE model trains faster" in v
    assert "ours 30.0 s and 12.0 s against the paper's 542 s and 215 s" in v
    v = P.table3_verdict(_t3(91.0, 40.0))
    assert "-1.00 points" in v and "does **not** reproduce" in v and "does **not** train faster" in v
    assert P.table3_verdict(None) == "Table III was not computed."


def test_fig7_and_fig8_verdicts():
    f7 = {"threshold": 0.05, "share_below_sae": 0.2, "share_below_bnsae": 0.6, "bnsae_sparser": True}
    assert P.fig7_verdict(f7) == ("Share of layer-2 activations below 0.05: BN-SAE 60.0%, plain SAE 20.0%. "
                                  "The paper's 'BN-SAE is sparser' reproduces.")
    assert P.fig7_verdict(dict(f7, bnsae_sparser=False)).endswith("does **not** reproduce.")
    assert P.fig7_verdict(None) == "Fig. 7 was not computed."
    words = {s: P.fig8_verdict({"share_iterations_bnsae_above": s}) for s in (1.0, 0.9, 0.6, 0.5, 0.3)}
    assert words[1.0].endswith("the claim reproduces.") and words[0.9].endswith("the claim reproduces.")
    assert words[0.6].endswith("partly reproduces.") and words[0.5].endswith("partly reproduces.")
    assert words[0.3].endswith("does **not** reproduce.") and "at 30% of supervised iterations" in words[0.3]
    assert P.fig8_verdict({}) == "Fig. 8 was not computed."


def test_iou_verdicts_count_objects_for_tables_ii_and_iv():
    t = pd.DataFrame({"object": ["a", "b", "c"], "sae+bnsae": [40.0, 20.0, 30.0],
                      "bnsae+bnsae": [10.0, 25.0, 35.0], "sae-reg": [30.0, 10.0, np.nan]})
    ok, wins, good = P.iou_counts(t, "sae+bnsae", "sae-reg")
    assert list(ok.object) == ["a", "b"] and (wins, good) == (2, 1)
    t2 = P.iou_verdict(t, "sae+bnsae", "sae-reg", "Table II")     # the NaN object is left out
    assert "higher top-1 IoU on 2 of 2 objects" in t2 and "exceeds 25% on 1 of 2" in t2
    assert "above 33%" in t2 and "Mean IoU 30.0% vs 20.0%" in t2
    t4 = P.iou_verdict(t, "sae+bnsae", "bnsae+bnsae", "Table IV")
    assert "higher top-1 IoU on 1 of 3 objects" in t4 and "exceeds 25% on 2 of 3" in t4
    assert "bnsae+bnsae's is at or below 25% on 2 of 3" in t4 and "unacceptable on all three" in t4
    assert P.iou_verdict(None, "sae+bnsae", "sae-reg", "Table II") == "Table II was not computed."
    assert P.iou_verdict(t.drop(columns="sae-reg"), "sae+bnsae", "sae-reg", "Table II") == "Table II was not computed."


def test_against_paper():
    cell = {"estimate": 0.5, "low": -0.2, "high": 1.1}
    assert P.against_paper(cell, 0.0) == "consistent with" and P.against_paper(cell, 1.1) == "consistent with"
    assert P.against_paper(cell, 1.81) == "differs from"


def test_detection_verdict_on_a_hand_built_summary():
    rows = [{"method": m, "detector": d, "split": "object", "folds": 5, "images": 40, "accuracy_mean": a,
             "accuracy_std": 0.05, "top5_mean": a + 0.1, "oracle_mean": 0.95, "train_images_per_fold": 32}
            for d, m, a in (("mined", "sae-reg", 0.70), ("mined", "sae+bnsae", 0.80),
                            ("paper", "sae-reg", 0.50), ("paper", "sae+bnsae", 0.60))]
    t2 = pd.DataFrame({"sae-reg": [30.0, 10.0, np.nan], "sae+bnsae": [40.0, 20.0, 50.0]})
    v = P.detection_verdict(pd.DataFrame(rows), t2).splitlines()
    assert v[0] == ("mined detector, object-wise 5-fold, 40 images searched: sae-reg 70.0 ± 5.0% (top-5 80.0%, "
                    "ceiling 95.0%), sae+bnsae 80.0 ± 5.0% (top-5 90.0%, ceiling 95.0%).")
    assert v[1].startswith("paper detector, object-wise")
    assert v[2].startswith("Best SAE+BN-SAE top-1: 80.0% (mined detector, 32 training images a fold), "
                           "above Lenz et al.'s 75.6% (object-wise")
    assert "20.0 points above the paper-protocol one" in v[3] and "about 22 times the training images" in v[3]
    assert v[4] == ("Table II: SAE+BN-SAE's top-1 IoU is higher than the two-layer SAE's on 2 of 2 objects "
                    "and above 25% on 1 of 2 (paper: higher on all, above 33%).")
    one = pd.DataFrame(rows[:2]).drop(columns="train_images_per_fold").assign(accuracy_mean=[0.6, 0.7])
    v = P.detection_verdict(one)
    assert "(mined detector, ? training images a fold), below Lenz et al.'s 75.6%" in v
    assert "paper-protocol" not in v and "Table II" not in v
