"""The paper's claims with paired bootstrap intervals, and the verdict each interval gives.

Every claimed difference of Shao et al. is scored as a number, a 95%
interval and the share of bootstrap resamples on the claimed side:

* accuracy differences (Table I gain of SAE+BN-SAE over the two-layer SAE,
  +1.81 points; Table III gap of SAE+BN-SAE over two BN-SAE layers, +8.41
  points): :func:`paired_accuracy_bootstrap` resamples *images* (the
  rectangles of one image are correlated), scores both methods on the same
  resampled test rectangles, and averages the difference over the seeds
  inside each resample (seeds draw split and initialisation);
* the training-time ratio (Table III, 2.52): :func:`ratio_bootstrap`
  resamples the paired training runs (one per seed or fold);
* per-case shares (Fig. 3 "mostly small", Fig. 7 "sparser"):
  :func:`mean_bootstrap` resamples test cases.

:func:`verdict` turns an interval into words: "reproduces" (the interval
lies on the claimed side of the reference), "same direction, not
significant" (the estimate does, the interval does not), "does not
reproduce" (the estimate is on the other side). The words follow from the
interval, never from the point estimate alone.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from ..models import canonical_method
from . import recognition

N_BOOT = 2000            # bootstrap resamples
LEVEL = 0.95             # interval coverage
REPRODUCES = "reproduces"
NOT_SIGNIFICANT = "same direction, not significant"
DOES_NOT = "does not reproduce"


def verdict(estimate: float, low: float, high: float, reference: float = 0.0, direction: int = 1) -> str:
    """The verdict word for a claim that the quantity is above (``direction=1``) or below ``reference``."""
    if not np.isfinite(estimate):
        return "n/a"
    e, lo, hi = (direction * (v - reference) for v in (estimate, low, high))
    lo, hi = min(lo, hi), max(lo, hi)
    if lo > 0:
        return REPRODUCES
    if e > 0:
        return NOT_SIGNIFICANT
    return DOES_NOT


def _interval(samples: np.ndarray) -> tuple[float, float]:
    a = (1 - LEVEL) / 2
    s = samples[np.isfinite(samples)]
    if not len(s):
        return float("nan"), float("nan")
    return float(np.quantile(s, a)), float(np.quantile(s, 1 - a))


def _cell(estimate, samples, reference, direction, unit, **extra) -> dict:
    low, high = _interval(samples)
    s = samples[np.isfinite(samples)]
    share = float(np.mean(direction * (s - reference) > 0)) if len(s) else float("nan")
    return {"estimate": float(estimate), "low": low, "high": high, "share_claimed_side": share,
            "reference": reference, "direction": direction, "unit": unit, "n_boot": int(len(samples)),
            "verdict": verdict(estimate, low, high, reference, direction), **extra}


def _correct(pred: pd.DataFrame, method: str) -> pd.Series:
    g = pred[(pred.method == method) & np.isfinite(pred.score)]
    if g.empty:
        raise ValueError(f"no predictions for method {method!r}")
    c = ((g.score > 0.5).astype(int) == g.label).astype(float)
    return pd.Series(c.to_numpy(), index=pd.MultiIndex.from_frame(g[["seed", "image_id", "rect_index"]]))


def paired_accuracy_bootstrap(pred: pd.DataFrame, a: str, b: str, n_boot: int = N_BOOT, seed: int = 0,
                              pool_seeds: bool = False) -> dict:
    """Accuracy of ``a`` minus ``b`` (points) with a paired bootstrap over images.

    ``pred``: rows of :func:`bnsae.experiments.recognition.predictions` (or
    of the cross-validation, where ``seed`` holds the fold). Only test
    rectangles scored by both methods count. Each resample draws the images
    with replacement (an image drawn twice counts twice in every seed); per
    seed, the accuracy difference over the drawn images' rectangles; the
    resample's value is the mean over seeds. ``pool_seeds``: the ``seed``
    column holds disjoint folds, so all are pooled into one accuracy (each
    image is in one fold).
    """
    ca, cb = _correct(pred, a), _correct(pred, b)
    both = ca.index.intersection(cb.index)
    df = pd.DataFrame({"a": ca.loc[both].to_numpy(), "b": cb.loc[both].to_numpy()},
                      index=both).reset_index()
    if pool_seeds:
        df["seed"] = 0
    images = np.sort(df.image_id.unique())
    seeds = np.sort(df.seed.unique())
    col = pd.Index(images).get_indexer(df.image_id)
    row = pd.Index(seeds).get_indexer(df.seed)
    shape = (len(seeds), len(images))
    n = np.zeros(shape)
    sa = np.zeros(shape)
    sb = np.zeros(shape)
    np.add.at(n, (row, col), 1.0)
    np.add.at(sa, (row, col), df.a.to_numpy())
    np.add.at(sb, (row, col), df.b.to_numpy())
    rng = np.random.default_rng(seed)
    W = rng.multinomial(len(images), np.full(len(images), 1.0 / len(images)), size=n_boot).astype(float)  # (B, I)

    def diff(w):                                   # w (B, I) -> (B,) mean over seeds of acc_a - acc_b
        tot = w @ n.T                              # (B, S)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = (w @ sa.T - w @ sb.T) / tot
        d[tot == 0] = np.nan
        return 100 * np.nanmean(d, axis=1)

    est = float(diff(np.ones((1, len(images))))[0])
    return _cell(est, diff(W), 0.0, 1, "points", a=a, b=b, n_images=int(len(images)),
                 n_rectangles=int(len(df) // max(1, len(seeds))), n_seeds=int(len(seeds)))


def ratio_bootstrap(times_a, times_b, n_boot: int = N_BOOT, seed: int = 0, reference: float = 1.0) -> dict:
    """``mean(times_a) / mean(times_b)`` with a bootstrap over the paired runs (seeds or folds).

    A single run gives no interval (NaN bounds): its verdict can only be
    "same direction, not significant" or "does not reproduce".
    """
    ta, tb = np.asarray(times_a, float), np.asarray(times_b, float)
    if ta.shape != tb.shape or not len(ta):
        raise ValueError("ratio_bootstrap needs the same number (> 0) of paired runs for both methods")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(ta), size=(n_boot, len(ta)))
    samples = ta[idx].mean(1) / tb[idx].mean(1)
    if len(ta) < 2:                    # one run: no interval, so at most "same direction, not significant"
        samples = np.full(n_boot, np.nan)
    return _cell(ta.mean() / tb.mean(), samples, reference, 1, "ratio", n_runs=int(len(ta)))


def mean_bootstrap(values, reference: float = 0.0, direction: int = 1, n_boot: int = N_BOOT, seed: int = 0,
                   unit: str = "share") -> dict:
    """Mean of per-case ``values`` with a bootstrap over the cases."""
    v = np.asarray(values, float)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(v), size=(n_boot, len(v)))
    return _cell(v.mean(), v[idx].mean(1), reference, direction, unit, n_cases=int(len(v)))


def format_cell(c: dict | None, digits: int = 2) -> str:
    """``"+1.23 [-0.40, 2.85], 93% > 0: same direction, not significant"`` (or the cell's note)."""
    if not c:
        return "n/a"
    if "note" in c and "estimate" not in c:
        return c["note"]
    f = f"{{:+.{digits}f}}" if c.get("unit") == "points" else f"{{:.{digits}f}}"
    side = ">" if c.get("direction", 1) > 0 else "<"
    ref = c.get("reference", 0.0)
    txt = f"{f.format(c['estimate'])}"
    if np.isfinite(c.get("low", np.nan)):
        txt += (f" [{f.format(c['low'])}, {f.format(c['high'])}], {100 * c['share_claimed_side']:.0f}% "
                f"{side} {ref:g}")
    return f"{txt}: {c['verdict']}"


# --------------------------------------------------------------------------- the recognition claims per reading
MIN_COVERAGE = 0.9       # a Table I rival must score this share of the test rectangles
TABLE1_OTHERS = ("chance", "jiang", "jiang+fpfh", "sae-l1", "sae-reg")    # the paper's Table I rows besides ours


def _scored(pred: pd.DataFrame) -> set:
    """Methods with at least one finite score (a baseline without input rows has none)."""
    return set(pred.method[np.isfinite(pred.score)])


def _name(base: str, reading: str) -> str:
    return canonical_method(f"{base}:{reading}")


def table1_claims(pred: pd.DataFrame, readings, n_boot: int = N_BOOT, pool_seeds: bool = False) -> dict:
    """Per reading: the gain over ``sae-reg`` (paper +1.81) and the margin over the best other Table I row.

    The "order" claim is that SAE+BN-SAE tops Table I: its margin over the
    best other method present (by point accuracy, softmax rows) among those
    scoring at least ``MIN_COVERAGE`` of the test rectangles (``jiang+fpfh``
    scores only images with a point cloud), with the paired interval.
    """
    have = _scored(pred)
    out = {}
    for r in readings:
        m = _name("sae+bnsae", r)
        if m not in have:
            continue
        cells = {}
        if "sae-reg" in have:
            cells["table1_gain"] = paired_accuracy_bootstrap(pred, m, "sae-reg", n_boot, pool_seeds=pool_seeds)
        n = len(_correct(pred, m))
        acc = {o: float(c.mean()) for o in TABLE1_OTHERS if o in have
               for c in [_correct(pred, o)] if len(c) >= MIN_COVERAGE * n}
        if acc:
            best = max(acc, key=acc.get)
            cells["table1_order"] = paired_accuracy_bootstrap(pred, m, best, n_boot, pool_seeds=pool_seeds)
        out[r] = cells
    return out


def table3_claims(pred: pd.DataFrame, readings, n_boot: int = N_BOOT, pool_seeds: bool = False) -> dict:
    """Per reading: SAE+BN-SAE minus two BN-SAE layers (paper +8.41 points) and the time ratio (paper 2.52)."""
    have = _scored(pred)
    out = {}
    for r in readings:
        a, b = _name("sae+bnsae", r), _name("bnsae+bnsae", r)
        if not {a, b} <= have:
            continue
        t = pred[pred.method.isin([a, b])].groupby(["method", "seed"]).train_seconds.first().unstack(0)
        out[r] = {"table3_gap": paired_accuracy_bootstrap(pred, a, b, n_boot, pool_seeds=pool_seeds),
                  "table3_time_ratio": ratio_bootstrap(t[a].to_numpy(), t[b].to_numpy(), n_boot)}
    return out


def sparsity_claims(acts_sae: np.ndarray, acts_bn: dict, threshold: float = 0.05, n_boot: int = N_BOOT) -> dict:
    """Fig. 7 per reading: share of layer-2 activations below ``threshold``, BN-SAE minus plain SAE,
    paired over the same test cases (each case's share over its units), bootstrap over cases."""
    s0 = (np.asarray(acts_sae) < threshold).mean(1)                     # (cases,)
    return {r: {"fig7_sparser": mean_bootstrap((np.asarray(a) < threshold).mean(1) - s0, 0.0, 1, n_boot,
                                               unit="share")} for r, a in acts_bn.items()}


def small_output_claims(outputs: dict, small: float = 0.1, n_boot: int = N_BOOT) -> dict:
    """Fig. 3 per reading: share of masked-layer outputs below ``small`` per test case, against one half
    ("the values of features filtered by the BN-based mask are mostly small")."""
    return {r: {"fig3_mostly_small": mean_bootstrap((np.asarray(o) < small).mean(1), 0.5, 1, n_boot,
                                                   unit="share")} for r, o in outputs.items()}


def aligned_curves(curves: pd.DataFrame, value: str = "test_acc") -> pd.DataFrame:
    """Fig. 8's curves (:func:`bnsae.experiments.recognition.learning_curves`) side by side,
    aligned stage by stage: rows ``(stage, iteration within the stage)`` in the order the
    stages ran (softmax, then fine-tuning), one column per variant. The softmax stage runs
    L-BFGS to a tolerance, so variants stop after different numbers of iterations; one that
    stopped earlier keeps its last value to the end of that stage (it has converged). Aligning
    by the overall step instead would set one variant's fine-tuning against another's softmax."""
    c = curves.copy()
    c["stage_step"] = c.groupby(["variant", "stage"], sort=False).cumcount() + 1
    order = list(dict.fromkeys(c["stage"]))
    piv = c.pivot_table(index=["stage", "stage_step"], columns="variant", values=value, sort=False)
    piv = piv.reindex(pd.MultiIndex.from_tuples(
        sorted(piv.index, key=lambda t: (order.index(t[0]), t[1])), names=piv.index.names))
    piv = piv.groupby(level="stage", sort=False).ffill()
    return piv[list(dict.fromkeys(c["variant"]))]


def learning_curve_claims(curves: pd.DataFrame, names: dict, reference: str = "sae-reg", few: int = 5) -> dict:
    """Fig. 8's two claims per reading from one training run each (no interval):
    ``fig8_always_higher``, the share of aligned iterations (:func:`aligned_curves`) at which
    the variant's test accuracy is above ``reference``'s (the paper: always), and
    ``fig8_above_half``, the first supervised iteration with test accuracy above 50% (the
    paper: within a few; ``few``). ``names`` maps variant -> reading."""
    piv = aligned_curves(curves)
    out = {}
    for m, r in names.items():
        above = float((piv[m] > piv[reference]).mean())
        passed = np.flatnonzero(piv[m].to_numpy() > 0.5)
        first = int(passed[0]) + 1 if len(passed) else None
        out[r] = {"fig8_always_higher": {"estimate": above, "unit": "share of iterations",
                                         "verdict": "reproduces" if above == 1.0 else "does not reproduce",
                                         "note_interval": "one training run (seed 0): no interval"},
                  "fig8_above_half": {"estimate": first if first is not None else float("nan"), "unit": "iteration",
                                      "verdict": "reproduces" if first is not None and first <= few
                                      else "does not reproduce",
                                      "note_interval": f"first supervised iteration with test accuracy > 50%; "
                                                      f"'a few' = {few}"}}
    return out


def protocols(study) -> list[str]:
    """The protocols the claims are scored on for ``study``: the paper's split, and k-fold image-wise
    cross-validation where the set has at most ``ExperimentConfig.claims_folds_max_images`` images."""
    e = study.prof.experiment
    out = ["paper split"]
    if len(set(np.asarray(study.table.image_id))) <= e.claims_folds_max_images:
        out.append(f"{e.folds}-fold image-wise")
    return out


def recognition_claims(study, table: str, readings, pred: pd.DataFrame | None = None, progress: bool = True,
                       n_boot: int = N_BOOT) -> dict:
    """``{protocol: {reading: {claim: cell}}}`` for Table I (``table="table1"``) or III (``"table3"``).

    ``pred``: the paper-split predictions already computed (else computed
    here); the cross-validated ones come from
    :func:`bnsae.experiments.recognition.cross_validation_predictions` (cached).
    """
    if table == "table1":
        methods = list(TABLE1_OTHERS) + [_name("sae+bnsae", r) for r in readings]
        score = table1_claims
    elif table == "table3":
        methods = [_name(b, r) for r in readings for b in ("sae+bnsae", "bnsae+bnsae")]
        score = table3_claims
    else:
        raise ValueError(f"table must be 'table1' or 'table3', not {table!r}")
    out = {}
    for proto in protocols(study):
        if proto == "paper split":
            p = pred if pred is not None else recognition.predictions(study, methods, progress=progress)
            out[proto] = score(p, readings, n_boot)
        else:
            cv_methods = [m for m in methods if m not in ("jiang", "jiang+fpfh", "chance")]
            p = recognition.cross_validation_predictions(study, cv_methods, study.prof.experiment.folds,
                                                         "image", 0, progress)
            out[proto] = score(p, readings, n_boot, pool_seeds=True)
    return out
