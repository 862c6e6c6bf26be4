"""Paired bootstrap intervals and verdicts (bnsae.experiments.claims) against closed-form cases."""
import numpy as np
import pandas as pd
import pytest

from bnsae.experiments import claims as C


def preds(correct_a, correct_b, images, seeds=None):
    """Prediction rows for methods a and b: one rectangle per entry, scores 0.9/0.1 give right/wrong."""
    seeds = seeds if seeds is not None else [0] * len(images)
    rows = []
    for k, (ca, cb, im, s) in enumerate(zip(correct_a, correct_b, images, seeds)):
        for m, c in (("a", ca), ("b", cb)):
            rows.append(dict(image_id=im, rect_index=k, label=1, method=m, seed=s, score=0.9 if c else 0.1,
                             train_seconds=1.0))
    return pd.DataFrame(rows)


def test_identical_predictions_zero_width_interval_at_zero():
    rng = np.random.default_rng(0)
    c = rng.random(200) > 0.3
    cell = C.paired_accuracy_bootstrap(preds(c, c, rng.integers(0, 20, 200)), "a", "b", n_boot=500)
    assert cell["estimate"] == 0 and cell["low"] == 0 and cell["high"] == 0
    assert cell["share_claimed_side"] == 0 and cell["verdict"] == C.DOES_NOT


def test_always_right_against_always_wrong_is_100_points():
    n = 50
    cell = C.paired_accuracy_bootstrap(preds([True] * n, [False] * n, np.arange(n) % 7), "a", "b", n_boot=300)
    assert cell["estimate"] == cell["low"] == cell["high"] == 100.0
    assert cell["share_claimed_side"] == 1.0 and cell["verdict"] == C.REPRODUCES
    assert cell["n_images"] == 7


def test_resamples_images_not_rectangles():
    # image 0: 10 rectangles where a wins, image 1: 10 where b wins. Resampling images, a resample
    # holding image 0 twice gives +100, image 1 twice -100, one of each 0: so the interval is [-100, 100].
    a = [True] * 10 + [False] * 10
    cell = C.paired_accuracy_bootstrap(preds(a, [not v for v in a], [0] * 10 + [1] * 10), "a", "b", n_boot=2000)
    assert cell["estimate"] == 0
    assert cell["low"] == -100 and cell["high"] == 100
    assert 0.15 < cell["share_claimed_side"] < 0.35        # P(image 0 drawn twice) = 1/4


def test_seeds_averaged_inside_and_folds_pooled():
    # seed 0: a right on both rectangles, b on none; seed 1: both right on both
    p = preds([True, True, True, True], [False, False, True, True], [0, 1, 0, 1], seeds=[0, 0, 1, 1])
    assert C.paired_accuracy_bootstrap(p, "a", "b", n_boot=50)["estimate"] == pytest.approx(50.0)
    # pooled (folds): the same 4 rectangles as one set: (4 - 2) / 4
    assert C.paired_accuracy_bootstrap(p, "a", "b", n_boot=50, pool_seeds=True)["estimate"] == pytest.approx(50.0)
    p2 = preds([True, True, True], [False, False, True], [0, 1, 2], seeds=[0, 0, 1])
    assert C.paired_accuracy_bootstrap(p2, "a", "b", n_boot=50)["estimate"] == pytest.approx(50.0)       # (100 + 0) / 2
    assert C.paired_accuracy_bootstrap(p2, "a", "b", n_boot=50, pool_seeds=True)["estimate"] == \
        pytest.approx(200 / 3)


def test_ratio_and_mean_bootstrap():
    c = C.ratio_bootstrap([2.0, 2.0, 2.0], [1.0, 1.0, 1.0], n_boot=100)
    assert c["estimate"] == c["low"] == c["high"] == 2.0 and c["verdict"] == C.REPRODUCES
    c = C.mean_bootstrap([0.6, 0.4], reference=0.5, n_boot=2000)
    assert c["estimate"] == pytest.approx(0.5) and c["low"] == pytest.approx(0.4) and c["high"] == pytest.approx(0.6)
    with pytest.raises(ValueError):
        C.ratio_bootstrap([1.0], [1.0, 2.0])


@pytest.mark.parametrize("est,lo,hi,word", [(2.0, 0.5, 3.0, C.REPRODUCES), (2.0, -1.0, 3.0, C.NOT_SIGNIFICANT),
                                            (-1.0, -2.0, 0.5, C.DOES_NOT), (0.0, 0.0, 0.0, C.DOES_NOT)])
def test_verdict_follows_the_interval(est, lo, hi, word):
    assert C.verdict(est, lo, hi) == word
    assert C.verdict(-est, -hi, -lo, direction=-1) == word       # a claim that the quantity is lower


def test_format_cell():
    cell = C.paired_accuracy_bootstrap(preds([True] * 4, [False] * 4, [0, 1, 2, 3]), "a", "b", n_boot=20)
    assert C.format_cell(cell) == "+100.00 [+100.00, +100.00], 100% > 0: reproduces"
    assert C.format_cell(None) == "n/a"


def test_one_run_has_no_interval_and_rivals_need_coverage():
    c = C.ratio_bootstrap([2.0], [1.0], n_boot=50)
    assert c["estimate"] == 2.0 and np.isnan(c["low"]) and c["verdict"] == C.NOT_SIGNIFICANT
    p = preds([True] * 10, [False] * 10, np.arange(10)).replace({"method": {"a": "sae+bnsae", "b": "sae-reg"}})
    rival = p[p.method == "sae-reg"].head(3).assign(method="jiang+fpfh", score=0.9)   # 3 of 10 rectangles, all right
    unscored = p[p.method == "sae-reg"].assign(method="jiang", score=np.nan)          # no input rows at all
    got = C.table1_claims(pd.concat([p, rival, unscored]), ["literal"], n_boot=50)["literal"]
    assert got["table1_order"]["b"] == "sae-reg" and got["table1_gain"]["estimate"] == 100.0


def test_learning_curves_are_aligned_stage_by_stage():
    """Softmax stops after 3 (reference) and 5 (variant) L-BFGS iterations; fine-tuning has 2
    epochs each. Aligned by stage the reference holds 0.7 for softmax iterations 4-5, and the
    variant is above it at 5 of 7 aligned iterations (by overall step it would be 1 of 5)."""
    from bnsae.experiments.claims import aligned_curves, learning_curve_claims
    rows = []
    for v, soft, fine in (("sae-reg", [0.4, 0.6, 0.7], [0.8, 0.9]),
                          ("sae+bnsae", [0.45, 0.55, 0.65, 0.75, 0.8], [0.85, 0.95])):
        h = [("softmax", a) for a in soft] + [("finetune", a) for a in fine]
        rows += [{"variant": v, "stage": s, "test_acc": a, "step": k + 1} for k, (s, a) in enumerate(h)]
    curves = pd.DataFrame(rows)
    piv = aligned_curves(curves)
    assert list(piv.index) == [("softmax", k) for k in range(1, 6)] + [("finetune", 1), ("finetune", 2)]
    np.testing.assert_allclose(piv["sae-reg"], [0.4, 0.6, 0.7, 0.7, 0.7, 0.8, 0.9])
    c = learning_curve_claims(curves, {"sae+bnsae": "literal"}, few=2)["literal"]
    assert c["fig8_always_higher"]["estimate"] == pytest.approx(5 / 7)
    assert c["fig8_always_higher"]["verdict"] == "does not reproduce"
    assert c["fig8_above_half"]["estimate"] == 2 and c["fig8_above_half"]["verdict"] == "reproduces"
