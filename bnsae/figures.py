"""Plots for the notebooks and the report: the paper's figures from computed data.

Each function takes what an experiment returned and draws it; none computes
a result (:func:`rank_table` only bins the ranks that the detection
experiment's per-image rows hold, for :func:`rank_histogram` and for
printing). Every figure is meant to read without the code: axis labels with
units, a title that says what is compared (the paper's figure number where it
is one of the paper's: Fig. 3 BN mask, Fig. 5 detections, Figs. 6 and 9 IoU
bars, Fig. 7 sparsity, Fig. 8 learning curves), a legend wherever several
series are drawn, and at most about 10 inches wide (a notebook column).

Colours come from seaborn's colour-blind-safe palette (:data:`PALETTE`,
``sns.color_palette("colorblind")``), never from matplotlib's default cycle:
:data:`COLORS` names one colour per role. Positive ground-truth rectangles are
blue and negatives orange (the paper's Fig. 5 uses red and yellow, a pair that
loses most of its contrast under deuteranopia); detections of SAE + BN-SAE are
green, of the two-layer SAE reddish purple (the paper's magenta), of two BN-SAE
layers vermillion. Any other series takes the next palette colour not already
used in the same figure (:func:`series_colors`).
"""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.colors import to_rgba
from matplotlib.patches import Patch, Polygon

from .config import CHANNELS
from .models import READING_FORMULAS

_PRE_MASK = {"literal": "a = W2 h1 + b2", "gate": "sigm(a), a = W2 h1 + b2", "input-mask": "a = W2 h1 + b2",
             "input-filter": "h1, the layer's input"}

PALETTE = sns.color_palette("colorblind").as_hex()
"""seaborn's colour-blind-safe palette (10 colours: blue, orange, green, vermillion, reddish purple,
tan, pink, grey, yellow, sky blue), the only colours the figures draw series with."""
_BLUE, _ORANGE, _GREEN, _VERMILLION, _PURPLE, _TAN, _PINK, _GREY, _YELLOW, _SKY = PALETTE

COLORS = {
    # ground truth (Fig. 5 a-c): the most distinct pair of the palette under all three colour-vision deficiencies
    "pos": _BLUE, "neg": _ORANGE,
    # methods (Figs. 5 d-f, 6, 8, 9): the two pairs the paper compares stay distinct under deuteranopia
    "sae+bnsae": _GREEN, "sae-reg": _PURPLE, "bnsae+bnsae": _VERMILLION, "sae-l1": _ORANGE,
    # roles for draw_rectangles(ax, rects, "<role>") and reference lines
    "candidate": _GREY, "top-1": _GREEN, "top-5": _VERMILLION, "hard-negative": _VERMILLION,
    "correct": _YELLOW, "reference": _GREY,
}
"""Colour per role (hex, from :data:`PALETTE`); a key can be passed as ``color`` to :func:`draw_rectangles`."""

ROLE_LABELS = {"pos": "positive (graspable)", "neg": "negative (not graspable)", "candidate": "candidate window",
               "top-1": "top-1 detection", "top-5": "top-5 detections", "hard-negative": "hard negative",
               "correct": "window passing the rectangle metric"}
"""Legend label :func:`draw_rectangles` gives a role colour when no ``label`` is passed."""

# colours for series without a COLORS entry, most distinct first; yellow last (faint on white)
_FALLBACK_ORDER = [_BLUE, _ORANGE, _SKY, _VERMILLION, _GREEN, _PURPLE, _PINK, _TAN, _GREY, _YELLOW]

MAX_WIDTH_IN = 10.0
"""The widest figure (inches) that fits a notebook column; no function here draws wider."""


def series_colors(names, avoid=()) -> dict:
    """One palette colour per series name: its :data:`COLORS` entry (a method name, or a paper
    column ``"paper <method> %"``) where it has one and that colour is still free, else the next
    palette colour not yet used in this figure nor in ``avoid`` (colours repeat only past 10 series)."""
    names = list(dict.fromkeys(names))
    out, used = {}, set(avoid)
    for n in names:
        c = COLORS.get(_method_key(n))
        if c is not None and c not in used:
            out[n] = c
            used.add(c)
    for n in names:
        if n not in out:
            free = [c for c in _FALLBACK_ORDER if c not in used] or _FALLBACK_ORDER
            out[n] = free[0]
            used.add(free[0])
    return out


def _paper_base(name) -> str:
    """``"paper sae-reg %"`` -> ``"sae-reg"``; other names unchanged."""
    s = str(name)
    s = s[len("paper "):] if s.startswith("paper ") else s
    return s[:-2] if s.endswith(" %") else s


def _method_key(name) -> str:
    """The :data:`COLORS` key of a method name or paper column, ``""`` for any other name."""
    s = _paper_base(name)
    return s if s in ("sae+bnsae", "sae-reg", "bnsae+bnsae", "sae-l1") else ""


def draw_rectangles(ax, rects, color, lw: float = 1.5, label: str | None = None, first_edge: bool = True):
    """Outline rectangles ``(K, 4, 2)`` (image pixels); the p1->p2 edge (the closing direction) drawn thicker.

    ``color`` is a key of :data:`COLORS` (``"pos"``, ``"neg"``, a method name, ``"candidate"``,
    ``"top-1"``, ``"top-5"``, ``"hard-negative"``, ``"correct"``; such a role is labelled for a
    legend by :data:`ROLE_LABELS` unless ``label`` is given) or any matplotlib colour, used as given.
    """
    role = color if isinstance(color, str) and color in COLORS else None
    if role is not None:
        color = COLORS[role]
        if label is None:
            label = ROLE_LABELS.get(role, role)
    for k, r in enumerate(np.asarray(rects).reshape(-1, 4, 2)):
        ax.add_patch(Polygon(r, closed=True, fill=False, edgecolor=color, lw=lw,
                             label=label if k == 0 else None))
        if first_edge:
            ax.plot(r[:2, 0], r[:2, 1], color=color, lw=lw * 2)


def show_grasps(ax, rgb, pos=None, neg=None, detections: dict | None = None, title: str = "",
                legend: bool | None = None):
    """An image with ground truth (Fig. 5 a-c) and/or top-1 detections (Fig. 5 d-f).

    Positives blue, negatives orange, each detection in its method's colour (:data:`COLORS`).
    ``legend``: ``None`` (default) adds one where two or more labelled series are drawn.
    An empty ``title`` gives one naming the paper's panel.
    """
    ax.imshow(rgb)
    if pos is not None:
        draw_rectangles(ax, pos, COLORS["pos"], label=ROLE_LABELS["pos"])
    if neg is not None:
        draw_rectangles(ax, neg, COLORS["neg"], label=ROLE_LABELS["neg"])
    dets = dict(detections or {})
    truth = [COLORS[k] for k, r in (("pos", pos), ("neg", neg)) if r is not None]
    det_colors = series_colors(dets, avoid=truth)
    for name, rect in dets.items():
        draw_rectangles(ax, rect, det_colors[name], lw=2.5, label=name)
    if not title:
        title = ("Fig. 5: ground truth and top-1 detections" if truth and dets else
                 "Fig. 5 (d-f): top-1 detection per method" if dets else
                 "Fig. 5 (a-c): ground-truth grasp rectangles")
    ax.set_title(title)
    ax.axis("off")
    n_series = (pos is not None) + (neg is not None) + len(dets)
    if legend or (legend is None and n_series >= 2):
        ax.legend(loc="lower left", fontsize=7, framealpha=0.85)


def crop_to(ax, rects, margin: int = 40, shape=(480, 640)):
    """Zoom an image axis onto the given rectangles (``margin`` in pixels, ``shape`` the image's (rows, cols))."""
    r = np.asarray(rects).reshape(-1, 2)
    ax.set_xlim(max(r[:, 0].min() - margin, 0), min(r[:, 0].max() + margin, shape[1]))
    ax.set_ylim(min(r[:, 1].max() + margin, shape[0]), max(r[:, 1].min() - margin, 0))


def show_channels(x, mask=None, size: int = 24, title: str = "", vmax=None):
    """The 7 channel blocks of one feature vector ``(4032,)`` (and its mask) as ``size`` x ``size`` pixel images.

    Each feature panel is coloured on its own symmetric scale (blue negative, red positive), whose
    limit the panel's title gives; mask panels run from 0 (black) to 1 (white).
    """
    x = np.asarray(x).reshape(len(CHANNELS), size, size)
    rows = 2 if mask is not None else 1
    fig, axes = plt.subplots(rows, len(CHANNELS), figsize=(1.4 * len(CHANNELS), 1.75 * rows + 0.5), squeeze=False)
    for c, name in enumerate(CHANNELS):
        v = vmax or np.abs(x[c]).max() or 1
        axes[0, c].imshow(x[c], cmap="RdBu_r", vmin=-v, vmax=v)
        axes[0, c].set_title(f"{name}\n(±{v:.2g})", fontsize=9)
        if mask is not None:
            axes[1, c].imshow(np.asarray(mask).reshape(len(CHANNELS), size, size)[c], cmap="gray", vmin=0, vmax=1)
            axes[1, c].set_title(f"mask {name}\n(0-1)", fontsize=9)
    for a in axes.ravel():
        a.axis("off")
    fig.suptitle(title or f"the {len(CHANNELS)} feature channels of one rectangle ({size}x{size} pixels each)"
                 + (" and their masks" if mask is not None else ""))
    fig.tight_layout()
    return fig


def input_grid(X, labels=None, channel: int = 0, n: int = 32, size: int = 24, title: str = ""):
    """A grid of ``size`` x ``size`` pixel inputs of one channel; border blue = positive, orange = negative
    (a legend says so)."""
    X = np.asarray(X)[:n].reshape(-1, len(CHANNELS), size, size)[:, channel]
    cols = 8
    rows = int(np.ceil(len(X) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 1.2, rows * 1.2 + 0.6), squeeze=False)
    for k, a in enumerate(axes.ravel()):
        a.set_xticks([]), a.set_yticks([])
        if k < len(X):
            a.imshow(X[k], cmap="gray")
            if labels is not None:
                for s in a.spines.values():
                    s.set_edgecolor(COLORS["pos"] if labels[k] == 1 else COLORS["neg"])
                    s.set_linewidth(2.5)
        else:
            a.axis("off")
    fig.suptitle(title or f"first {len(X)} inputs, channel {CHANNELS[channel]} ({size}x{size} pixels each)")
    if labels is not None:
        fig.legend(handles=[Patch(facecolor="none", edgecolor=COLORS[k], lw=2.5, label=ROLE_LABELS[k])
                            for k in ("pos", "neg")], loc="lower center", ncol=2, fontsize=8, frameon=False)
        fig.tight_layout(rect=(0, 0.06, 1, 1))
    else:
        fig.tight_layout()
    return fig


def show_filters(W, n: int = 16, size: int = 24, title: str | None = None):
    """First ``n`` rows of a ``(H, 4032)`` weight matrix: one row per hidden unit, one column per channel,
    each ``size`` x ``size`` pixels on the unit's own symmetric scale (blue negative, red positive)."""
    W = np.asarray(W)[:n].reshape(-1, len(CHANNELS), size, size)
    fig, axes = plt.subplots(len(W), len(CHANNELS), figsize=(len(CHANNELS) * 1.1 + 0.3, len(W) * 1.1 + 0.4),
                             squeeze=False)
    for j in range(len(W)):
        v = np.abs(W[j]).max() or 1
        for c in range(len(CHANNELS)):
            axes[j, c].imshow(W[j, c], cmap="RdBu_r", vmin=-v, vmax=v)
            axes[j, c].set_xticks([]), axes[j, c].set_yticks([])
            if j == 0:
                axes[j, c].set_title(CHANNELS[c], fontsize=8)
        axes[j, 0].set_ylabel(f"unit {j}", fontsize=7)
    fig.suptitle(f"layer-1 filters: first {len(W)} hidden units (rows) x {len(CHANNELS)} channels"
                 if title is None else title)
    fig.tight_layout()
    return fig


_PANEL_YLABELS = {"pre_mask": "value", "mask": "mask M (0-1)", "masked": "value", "output": "activation (0-1)"}


def mask_panels_figure(panels: dict, case: int = 0, title: str = ""):
    """Fig. 3: features before the mask, the mask, masked features, layer output, for one case.

    One bar per layer-2 unit. The labels follow ``panels["reading"]`` (default: the literal
    reading); an empty ``title`` gives ``"Fig. 3 (<reading> reading): ..."``.
    """
    r = panels.get("reading", "literal")
    mask_f, out_f = READING_FORMULAS[r]
    keys = [("pre_mask", f"(a) before mask: {_PRE_MASK[r]}"), ("mask", f"(b) mask {mask_f}"),
            ("masked", "(c) masked: M * (a)"), ("output", f"(d) output {out_f}")]
    fig, axes = plt.subplots(len(keys), 1, figsize=(9, 7), sharex=True)
    for a, (k, lab) in zip(axes, keys):
        v = panels[k][case]
        # one artist for all units (a bar a unit, width 1): the explorer redraws this on every change
        a.stairs(v, np.arange(len(v) + 1) - 0.5, baseline=0.0, fill=True,
                 color=PALETTE[0] if k != "mask" else PALETTE[1])
        a.axhline(0, color=COLORS["reference"], lw=0.6)
        a.set_ylabel(_PANEL_YLABELS[k], fontsize=9)
        a.set_title(lab, fontsize=9, loc="left")
    axes[-1].set_xlabel("layer-2 unit (index)")
    fig.suptitle(title or f"Fig. 3 ({r} reading): the BN mask of one test case, unit by unit")
    fig.tight_layout()
    return fig


def sparsity_histograms(acts: dict, bins: int = 40, title: str = "Fig. 7: layer-2 activations"):
    """Fig. 7: histograms of activations, one colour per layer kind."""
    fig, ax = plt.subplots(figsize=(7, 4))
    colors = series_colors(acts)
    for name, a in acts.items():
        ax.hist(np.asarray(a).ravel(), bins=bins, range=(0, 1), alpha=0.55, label=name, color=colors[name])
    ax.set_xlabel("activation value (0-1)")
    ax.set_ylabel("number of activations (count)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    return fig


def sparsity_histogram_panels(acts: dict, reference: str, bins: int = 40,
                              title: str = "Fig. 7: layer-2 activations per reading"):
    """Fig. 7 per reading: one panel per entry of ``acts`` other than ``reference``, the
    ``reference`` layer (the plain SAE, grey) drawn in each; same axes as the paper's (value 0-1, count).

    Panels are laid out at most 3 to a row (4 as 2 x 2) so the figure stays within a notebook column.
    """
    names = [n for n in acts if n != reference]
    ncols = int(np.ceil(len(names) / np.ceil(len(names) / 3))) if names else 1
    nrows = int(np.ceil(len(names) / ncols)) if names else 1
    fig, axes = plt.subplots(nrows, ncols, figsize=(min(4.2, 9.9 / ncols) * ncols, 3.4 * nrows + 0.4),
                             sharey=True, squeeze=False)
    ref = np.asarray(acts[reference]).ravel()
    for ax, name in zip(axes.ravel(), names):
        ax.hist(ref, bins=bins, range=(0, 1), alpha=0.5, label=reference, color=COLORS["reference"])
        ax.hist(np.asarray(acts[name]).ravel(), bins=bins, range=(0, 1), alpha=0.6, label=name, color=PALETTE[0])
        ax.set_xlabel("activation value (0-1)")
        ax.set_title(f"{name} vs {reference}", fontsize=9)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("number of activations (count)")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def learning_curves_figure(df: pd.DataFrame, title: str = "Fig. 8: accuracy per iteration"):
    """Fig. 8: train (left) and test (right) accuracy (%) per supervised iteration per variant.

    ``df``: ``step``, ``variant`` and ``train_acc`` / ``test_acc`` as fractions (0-1). Each variant
    has its own colour and dash pattern (so that five variants stay apart in grey scale too); the
    legend, in the right panel, holds for both.
    """
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    palette = series_colors(df.variant.unique())
    pct = df.assign(train_acc=100 * df["train_acc"], test_acc=100 * df["test_acc"])
    for ax, col, lab in zip(axes, ["train_acc", "test_acc"], ["training set", "test set"]):
        sns.lineplot(data=pct, x="step", y=col, hue="variant", style="variant", ax=ax, palette=palette)
        ax.set_xlabel("iteration (supervised stages)")
        ax.set_ylabel("accuracy (%)")
        ax.set_title(f"accuracy on the {lab}", fontsize=10)
        ax.grid(alpha=0.3)
    if axes[0].get_legend() is not None:
        axes[0].get_legend().remove()
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def threshold_curve_figure(curve: pd.DataFrame, tau: float | None = None,
                           title: str = "Test accuracy and BN-mask sparsity against the threshold tau"):
    """Accuracy and mask sparsity (fractions, 0-1) against the threshold tau; ``tau`` marks the current one."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(curve.tau, curve.accuracy, "o-", color=PALETTE[0], label="test accuracy")
    ax.plot(curve.tau, curve.sparsity, "s-", color=PALETTE[1], label="mask sparsity (share zeroed)")
    if tau is not None:
        ax.axvline(tau, color=COLORS["reference"], ls="--", lw=1, label=f"current tau = {tau:.2f}")
    ax.set_xlabel("mask threshold tau (entries of M below it set to 0)")
    ax.set_ylabel("fraction (0-1)")
    ax.set_ylim(0, 1.02)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def iou_bars(table: pd.DataFrame, methods, paper_cols=None, title: str | None = None):
    """Figs. 6 and 9: per-object top-1 IoU (%) bars (ours solid, the paper's hatched, in the method's colour).

    An absent ``title`` names Fig. 9 (the ablation) where a method is ``bnsae+bnsae``, else Fig. 6.
    The width grows with the number of objects up to 10 inches (object names are rotated); the legend
    stands right of the axes.
    """
    objects = table.index.tolist()
    cols = list(methods) + list(paper_cols or [])
    methods = list(methods)
    colors = series_colors(methods + [c for c in paper_cols or [] if _paper_base(c) not in methods])
    colors.update({c: colors[_paper_base(c)] for c in paper_cols or [] if _paper_base(c) in methods})
    # the legend sits right of the bars (it would hide them inside): 2.6 in of the width
    fig, ax = plt.subplots(figsize=(min(MAX_WIDTH_IN, max(6, 1.3 * len(objects)) + 2.6), 4))
    w = 0.8 / len(cols)
    for k, c in enumerate(cols):
        paper = c in (paper_cols or [])
        # the paper's bars: a light face with a hatch in the method's colour
        ax.bar(np.arange(len(objects)) + k * w, table[c].to_numpy(), width=w, label=c,
               hatch="//" if paper else None, facecolor=to_rgba(colors[c], 0.35 if paper else 1.0),
               edgecolor=colors[c], lw=0.8 if paper else 0)
    ax.axhline(25, color=COLORS["reference"], ls="--", lw=1, label="25% (rectangle metric)")
    ax.set_xticks(np.arange(len(objects)) + 0.4 - w / 2)
    ax.set_xticklabels(objects, rotation=30, ha="right")
    ax.set_xlabel("object")
    ax.set_ylabel("mean top-1 IoU (%)")
    if title is None:
        fig_no = 9 if any(_method_key(m) == "bnsae+bnsae" for m in methods) else 6
        title = f"Fig. {fig_no}: top-1 IoU per object, " + " vs ".join(map(str, methods))
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.tight_layout()
    return fig


def point_cloud_figure(points, colors=None, n: int = 15000, seed: int = 0, title: str = "point cloud"):
    """A 3-D scatter of an (N, 3) point array (metres), subsampled to ``n`` points.

    Points take ``colors`` (their RGB, 0-1) where given, else are coloured by depth z with a colour bar.
    ``title`` heads the figure; the axes' title says how many points are shown.
    (Open3D geometry can be passed as ``np.asarray(pcd.points)``; no Open3D
    window or web visualiser is opened, so it runs headless.)
    """
    pts = np.asarray(points)
    keep = np.isfinite(pts).all(1)
    pts = pts[keep]
    total = len(pts)
    cols = None if colors is None else np.asarray(colors)[keep]
    if len(pts) > n:
        sel = np.random.default_rng(seed).choice(len(pts), n, replace=False)
        pts = pts[sel]
        cols = None if cols is None else cols[sel]
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    sc = ax.scatter(pts[:, 0], pts[:, 2], -pts[:, 1], s=0.5, c=cols if cols is not None else pts[:, 2],
                    cmap=None if cols is not None else "viridis")
    ax.set_xlabel("x (m)"), ax.set_ylabel("z, depth (m)"), ax.set_zlabel("-y (m)")
    ax.view_init(elev=25, azim=-70)
    if cols is None:
        fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.1, label="depth z (m)")
    ax.set_title(f"{len(pts)} of {total} finite points, camera frame", fontsize=9)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def saturation_figure(prob32, margins,
                      title: str = "Scores of one image's candidate windows: float32 probability vs logit margin"):
    """Histograms of the same candidates' float32 P(graspable) and logit margins: where many
    probabilities are exactly 1.0 the ranking must use the margin (bnsae.detection)."""
    prob32, margins = np.asarray(prob32), np.asarray(margins)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    axes[0].hist(prob32, bins=50, color=PALETTE[0])
    axes[0].set_xlabel("P(graspable), float32 softmax (0-1)")
    axes[0].set_ylabel("candidate windows (count)")
    axes[0].set_title(f"probability: {int((prob32 == 1.0).sum())} of {len(prob32)} are exactly 1.0", fontsize=10)
    axes[1].hist(margins, bins=50, color=PALETTE[1])
    axes[1].set_xlabel("logit margin z1 - z0 (log-odds)")
    axes[1].set_ylabel("candidate windows (count)")
    axes[1].set_title("margin: the same windows still differ", fontsize=10)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


RANK_EDGES = (1, 5, 20, 100, 300)
"""Upper (1-based) rank of each bin of :func:`rank_table` but the last two: rank 1 (top-1), 2-5 (top-5),
6-20, 21-100, 101-300 (the windows the symmetric rerank rescores, ``SearchConfig.rerank_top``'s paper
default), then beyond 300 and no correct window at all (the search's ceiling missed)."""

_NO_CORRECT = "none correct (ceiling missed)"


def _rank_labels(edges) -> list:
    """Bin labels for ``edges``: ``"1 (top-1)"``, ``"2-5"``, ..., ``"> 300"``, then the no-correct bin."""
    labels, lo = [], 1
    for hi in edges:
        labels.append(f"{hi} (top-1)" if (lo, hi) == (1, 1) else str(hi) if lo == hi else f"{lo}-{hi}")
        lo = hi + 1
    return labels + [f"> {edges[-1]}", _NO_CORRECT]


def rank_table(per_image: pd.DataFrame, methods=None, edges=RANK_EDGES) -> pd.DataFrame:
    """Where the true grasp ranks: per method, the images by the 1-based rank of their first window that
    passes the rectangle metric (``first_correct_rank + 1``; ``-1``, no candidate passes, is the last bin).

    ``per_image``: one row per searched image and method (:func:`bnsae.experiments.detection.detection_results`'s
    rows of one detector), with columns ``method`` and ``first_correct_rank`` (0-based, -1: none). Bins: rank
    ``1`` up to ``edges[0]``, then ``edges[k-1] + 1`` to ``edges[k]``, beyond ``edges[-1]``, and none.
    Returns one row per bin (index ``"rank of the first correct window"``) and, per method, columns
    ``"<method>: images"`` (count), ``"<method>: %"`` (share of the method's images) and
    ``"<method>: cumulative %"`` (share with a correct window at that rank or better: the first bin is top-1,
    the one ending at 5 top-5, the one beyond the last edge the search's ceiling; empty for the none bin).
    """
    edges = [int(e) for e in edges]
    if not edges or edges[0] < 1 or any(b <= a for a, b in zip(edges, edges[1:])):
        raise ValueError(f"rank edges must be increasing ranks from 1 up, not {edges}")
    missing = {"method", "first_correct_rank"} - set(per_image.columns)
    if missing:
        raise ValueError(f"per-image rows lack column(s) {sorted(missing)} (need method, first_correct_rank)")
    methods = list(dict.fromkeys(methods if methods is not None else per_image["method"]))
    labels = _rank_labels(edges)
    out = pd.DataFrame(index=pd.Index(labels, name="rank of the first correct window"))
    for m in methods:
        rows = per_image[per_image["method"] == m]
        if rows.empty:
            raise ValueError(f"no per-image rows for method {m!r}")
        if "detector" in rows and rows["detector"].nunique() > 1:
            raise ValueError(f"per-image rows of {m!r} hold several detectors ({sorted(rows['detector'].unique())}):"
                             " pass one detector's rows")
        r = rows["first_correct_rank"].to_numpy()
        if not np.issubdtype(r.dtype, np.number) or np.any(r != np.round(r)) or np.any(r < -1):
            raise ValueError(f"first_correct_rank of {m!r} must be whole numbers >= -1 (-1: none correct)")
        r = r.astype(np.int64)
        # rank + 1 in (0, edges[0]] -> bin 0, ..., beyond edges[-1] -> len(edges); none -> the last bin
        b = np.where(r < 0, len(edges) + 1, np.searchsorted(edges, r + 1, side="left"))
        counts = np.bincount(b, minlength=len(labels))
        share = 100.0 * counts / len(r)
        out[f"{m}: images"] = counts
        out[f"{m}: %"] = share
        out[f"{m}: cumulative %"] = np.append(np.cumsum(share[:-1]), np.nan)
    return out


def rank_histogram(per_image: pd.DataFrame, methods=None, protocol: str = "", edges=RANK_EDGES,
                   title: str | None = None):
    """Bars of :func:`rank_table`: per rank bin, the share of images (%) whose first correct window
    ranks there, one bar per method side by side in the method colours (:func:`series_colors`).

    The first bar is top-1; the bars up to the last edge are images the ranking could fix (a correct
    window is among the rescored ones); the last, images whose candidates hold no correct window at all
    (only the search's candidates can fix those). ``protocol`` (e.g. ``"object-wise folds, search-trained
    evaluator"``) goes into the default title; the legend gives each method's number of images.
    """
    table = rank_table(per_image, methods, edges)
    methods = [c[: -len(": images")] for c in table.columns if c.endswith(": images")]
    colors = series_colors(methods)
    fig, ax = plt.subplots(figsize=(min(MAX_WIDTH_IN, 8.5), 4))
    x = np.arange(len(table))
    w = 0.8 / len(methods)
    for k, m in enumerate(methods):
        n = int(table[f"{m}: images"].sum())
        ax.bar(x + (k - (len(methods) - 1) / 2) * w, table[f"{m}: %"].to_numpy(), width=w, color=colors[m],
               label=f"{m} ({n} images)")
    ax.set_xticks(x)
    ax.set_xticklabels([s.replace(" (", "\n(") for s in table.index], fontsize=9)
    ax.set_xlabel("rank of the first window passing the rectangle metric (1 = top-1)")
    ax.set_ylabel("searched images (%)")
    ax.set_title(title or "Where the true grasp ranks" + (f": {protocol}" if protocol else ""), fontsize=10)
    top = float(np.nanmax([table[f"{m}: %"].max() for m in methods]))
    ax.set_ylim(0, max(top, 1.0) * 1.22)                 # headroom: the legend stands above the bars
    ax.legend(fontsize=8, loc="upper center", ncol=len(methods), frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return fig
