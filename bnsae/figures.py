"""Plots for the notebooks and the report: the paper's figures from computed data.

Each function takes what an experiment returned and draws it; none computes
a result. Colours follow the paper: positive ground truth red, negative
yellow (Fig. 5); detections of SAE + BN-SAE green, of the two-layer SAE magenta.
"""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.patches import Polygon

from .config import CHANNELS
from .models import READING_FORMULAS

_PRE_MASK = {"literal": "a = W2 h1 + b2", "gate": "sigm(a), a = W2 h1 + b2", "input-mask": "a = W2 h1 + b2",
             "input-filter": "h1, the layer's input"}

COLORS = {"pos": "red", "neg": "yellow", "sae+bnsae": "lime", "sae-reg": "magenta",
          "bnsae+bnsae": "cyan", "sae-l1": "orange"}


def draw_rectangles(ax, rects, color, lw: float = 1.5, label: str | None = None, first_edge: bool = True):
    """Outline rectangles ``(K, 4, 2)``; the p1->p2 edge (the closing direction) drawn thicker."""
    for k, r in enumerate(np.asarray(rects).reshape(-1, 4, 2)):
        ax.add_patch(Polygon(r, closed=True, fill=False, edgecolor=color, lw=lw,
                             label=label if k == 0 else None))
        if first_edge:
            ax.plot(r[:2, 0], r[:2, 1], color=color, lw=lw * 2)


def show_grasps(ax, rgb, pos=None, neg=None, detections: dict | None = None, title: str = ""):
    """An image with ground truth (Fig. 5 a-c) and/or top-1 detections (Fig. 5 d-f)."""
    ax.imshow(rgb)
    if pos is not None:
        draw_rectangles(ax, pos, COLORS["pos"], label="positive")
    if neg is not None:
        draw_rectangles(ax, neg, COLORS["neg"], label="negative")
    for name, rect in (detections or {}).items():
        draw_rectangles(ax, rect, COLORS.get(name, "white"), lw=2.5, label=name)
    ax.set_title(title)
    ax.axis("off")


def crop_to(ax, rects, margin: int = 40, shape=(480, 640)):
    """Zoom an image axis onto the given rectangles."""
    r = np.asarray(rects).reshape(-1, 2)
    ax.set_xlim(max(r[:, 0].min() - margin, 0), min(r[:, 0].max() + margin, shape[1]))
    ax.set_ylim(min(r[:, 1].max() + margin, shape[0]), max(r[:, 1].min() - margin, 0))


def show_channels(x, mask=None, size: int = 24, title: str = "", vmax=None):
    """The 7 channel blocks of one feature vector ``(4032,)`` (and its mask) as images."""
    x = np.asarray(x).reshape(len(CHANNELS), size, size)
    rows = 2 if mask is not None else 1
    fig, axes = plt.subplots(rows, len(CHANNELS), figsize=(2 * len(CHANNELS), 2.1 * rows), squeeze=False)
    for c, name in enumerate(CHANNELS):
        v = vmax or np.abs(x[c]).max() or 1
        axes[0, c].imshow(x[c], cmap="RdBu_r", vmin=-v, vmax=v)
        axes[0, c].set_title(name)
        if mask is not None:
            axes[1, c].imshow(np.asarray(mask).reshape(len(CHANNELS), size, size)[c], cmap="gray", vmin=0, vmax=1)
            axes[1, c].set_title(f"mask {name}")
    for a in axes.ravel():
        a.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def input_grid(X, labels=None, channel: int = 0, n: int = 32, size: int = 24, title: str = ""):
    """A grid of 24x24 inputs of one channel; green border = positive, red = negative."""
    X = np.asarray(X)[:n].reshape(-1, len(CHANNELS), size, size)[:, channel]
    cols = 8
    rows = int(np.ceil(len(X) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 1.2, rows * 1.2), squeeze=False)
    for k, a in enumerate(axes.ravel()):
        a.set_xticks([]), a.set_yticks([])
        if k < len(X):
            a.imshow(X[k], cmap="gray")
            if labels is not None:
                for s in a.spines.values():
                    s.set_edgecolor("green" if labels[k] == 1 else "red")
                    s.set_linewidth(2)
        else:
            a.axis("off")
    fig.suptitle(title or f"channel {CHANNELS[channel]}")
    fig.tight_layout()
    return fig


def show_filters(W, n: int = 16, size: int = 24, title: str = "layer-1 filters"):
    """First ``n`` rows of a ``(H, 4032)`` weight matrix, one column per channel."""
    W = np.asarray(W)[:n].reshape(-1, len(CHANNELS), size, size)
    fig, axes = plt.subplots(len(W), len(CHANNELS), figsize=(len(CHANNELS) * 1.1, len(W) * 1.1), squeeze=False)
    for j in range(len(W)):
        v = np.abs(W[j]).max() or 1
        for c in range(len(CHANNELS)):
            axes[j, c].imshow(W[j, c], cmap="RdBu_r", vmin=-v, vmax=v)
            axes[j, c].set_xticks([]), axes[j, c].set_yticks([])
            if j == 0:
                axes[j, c].set_title(CHANNELS[c], fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def mask_panels_figure(panels: dict, case: int = 0, title: str = ""):
    """Fig. 3: features before the mask, the mask, masked features, layer output, for one case.

    The labels follow ``panels["reading"]`` (default: the literal reading).
    """
    r = panels.get("reading", "literal")
    mask_f, out_f = READING_FORMULAS[r]
    keys = [("pre_mask", f"(a) before mask: {_PRE_MASK[r]}"), ("mask", f"(b) mask {mask_f}"),
            ("masked", "(c) masked: M * (a)"), ("output", f"(d) output {out_f}")]
    fig, axes = plt.subplots(len(keys), 1, figsize=(9, 7), sharex=True)
    for a, (k, lab) in zip(axes, keys):
        v = panels[k][case]
        a.bar(np.arange(len(v)), v, width=1.0, color="tab:blue" if k != "mask" else "tab:orange")
        a.set_ylabel(k)
        a.set_title(lab, fontsize=9, loc="left")
    axes[-1].set_xlabel("layer-2 unit")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def sparsity_histograms(acts: dict, bins: int = 40, title: str = "Fig. 7: layer-2 activations"):
    """Fig. 7: histograms of activations, one colour per layer kind."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, a in acts.items():
        ax.hist(np.asarray(a).ravel(), bins=bins, range=(0, 1), alpha=0.55, label=name)
    ax.set_xlabel("activation value")
    ax.set_ylabel("number of activations")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    return fig


def sparsity_histogram_panels(acts: dict, reference: str, bins: int = 40,
                              title: str = "Fig. 7: layer-2 activations per reading"):
    """Fig. 7 per reading: one panel per entry of ``acts`` other than ``reference``, the
    ``reference`` layer (the plain SAE) drawn in each; same axes as the paper's (value 0-1, count)."""
    names = [n for n in acts if n != reference]
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.6), sharey=True, squeeze=False)
    for ax, name in zip(axes[0], names):
        ax.hist(np.asarray(acts[reference]).ravel(), bins=bins, range=(0, 1), alpha=0.5, label=reference,
                color="tab:gray")
        ax.hist(np.asarray(acts[name]).ravel(), bins=bins, range=(0, 1), alpha=0.6, label=name, color="tab:blue")
        ax.set_xlabel("activation value")
        ax.set_title(name, fontsize=9)
        ax.legend(fontsize=7)
    axes[0, 0].set_ylabel("number of activations")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def learning_curves_figure(df: pd.DataFrame, title: str = "Fig. 8: accuracy per iteration"):
    """Fig. 8: train (left) and test (right) accuracy per supervised iteration per variant."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, col, lab in zip(axes, ["train_acc", "test_acc"], ["training accuracy", "testing accuracy"]):
        sns.lineplot(data=df, x="step", y=col, hue="variant", ax=ax,
                     palette={v: COLORS.get(v) or sns.color_palette("tab10")[k % 10] for k, v in enumerate(df.variant.unique())})
        ax.set_xlabel("iteration (supervised stages)")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def threshold_curve_figure(curve: pd.DataFrame, tau: float | None = None):
    """Accuracy and mask sparsity against the threshold tau."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(curve.tau, curve.accuracy, "o-", label="test accuracy")
    ax.plot(curve.tau, curve.sparsity, "s-", label="mask sparsity (share zeroed)")
    if tau is not None:
        ax.axvline(tau, color="k", ls="--", lw=1)
    ax.set_xlabel("tau")
    ax.set_ylim(0, 1.02)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def iou_bars(table: pd.DataFrame, methods, paper_cols=None, title: str = "IoU of the top-1 grasp per object"):
    """Figs. 6 and 9: per-object IoU bars (ours solid, the paper's hatched)."""
    objects = table.index.tolist()
    cols = list(methods) + list(paper_cols or [])
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(objects)), 4))
    w = 0.8 / len(cols)
    for k, c in enumerate(cols):
        paper = c in (paper_cols or [])
        ax.bar(np.arange(len(objects)) + k * w, table[c].to_numpy(), width=w, label=c,
               hatch="//" if paper else None, alpha=0.6 if paper else 1.0,
               color=COLORS.get(c.replace("paper ", ""), None))
    ax.axhline(25, color="k", ls="--", lw=1, label="25% (rectangle metric)")
    ax.set_xticks(np.arange(len(objects)) + 0.4 - w / 2)
    ax.set_xticklabels(objects, rotation=30, ha="right")
    ax.set_ylabel("IoU (%)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def point_cloud_figure(points, colors=None, n: int = 15000, seed: int = 0, title: str = "point cloud"):
    """A 3-D scatter of an (N, 3) point array (metres), subsampled to ``n`` points.

    (Open3D geometry can be passed as ``np.asarray(pcd.points)``; no Open3D
    window or web visualiser is opened, so it runs headless.)
    """
    pts = np.asarray(points)
    keep = np.isfinite(pts).all(1)
    pts = pts[keep]
    cols = None if colors is None else np.asarray(colors)[keep]
    if len(pts) > n:
        sel = np.random.default_rng(seed).choice(len(pts), n, replace=False)
        pts = pts[sel]
        cols = None if cols is None else cols[sel]
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.scatter(pts[:, 0], pts[:, 2], -pts[:, 1], s=0.5, c=cols if cols is not None else pts[:, 2], cmap=None)
    ax.set_xlabel("x (m)"), ax.set_ylabel("z (m)"), ax.set_zlabel("-y (m)")
    ax.view_init(elev=25, azim=-70)
    ax.set_title(title)
    fig.tight_layout()
    return fig


def saturation_figure(prob32, margins, title: str = "Scores of one image's candidates"):
    """Histograms of the same candidates' float32 P(graspable) and logit margins: where many
    probabilities are exactly 1.0 the ranking must use the margin (bnsae.detection)."""
    prob32, margins = np.asarray(prob32), np.asarray(margins)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    axes[0].hist(prob32, bins=50, color=sns.color_palette("colorblind")[0])
    axes[0].set_xlabel("P(graspable), float32 softmax")
    axes[0].set_ylabel("candidates")
    axes[0].set_title(f"{int((prob32 == 1.0).sum())} of {len(prob32)} are exactly 1.0")
    axes[1].hist(margins, bins=50, color=sns.color_palette("colorblind")[1])
    axes[1].set_xlabel("logit margin z1 - z0 (log-odds)")
    axes[1].set_title("the margins still differ")
    fig.suptitle(title)
    fig.tight_layout()
    return fig
