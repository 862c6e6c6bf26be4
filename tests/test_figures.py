"""Figures read without the code (issue 14): axis labels, titles, legends, colour-blind-safe colours, width.

Every public function of :mod:`bnsae.figures` is drawn from small hand-made inputs and checked
for what a reader needs: each axes that holds data has x and y labels (a shared axis labelled
once counts; image panels have their axis off or no ticks), the figure or every axes has a
title, a legend wherever several series are drawn, colours only from seaborn's colour-blind
palette, and a width of at most 10 inches.
"""
import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402
import seaborn as sns  # noqa: E402
import torch  # noqa: E402
from matplotlib.colors import to_rgb, to_rgba  # noqa: E402

from bnsae import figures  # noqa: E402
from bnsae.config import CHANNELS  # noqa: E402

D = len(CHANNELS) * 24 * 24
PALETTE_RGB = {tuple(np.round(c, 3)) for c in sns.color_palette("colorblind")}


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


# -- what every figure must satisfy ---------------------------------------------------------------

def _is_colorbar(ax):
    return getattr(ax, "_colorbar", None) is not None


def _holds_data(ax):
    return bool(ax.lines or ax.patches or ax.collections or ax.images)


def _is_image_panel(ax):
    """An image (outlines drawn on it allowed) with its axis off or without ticks: pixels need no axis labels."""
    no_ticks = not ax.get_xticks().size and not ax.get_yticks().size
    return bool(ax.images) and (not ax.axison or no_ticks)


def _label(ax, which):
    """The axis label, or a label of an axes that shares this axis (labelled once for the row/column)."""
    get = {"x": lambda a: a.get_xlabel(), "y": lambda a: a.get_ylabel()}[which]
    shared = (ax.get_shared_x_axes() if which == "x" else ax.get_shared_y_axes()).get_siblings(ax)
    return next((get(a) for a in [ax, *shared] if get(a).strip()), "")


def _fig_title(fig):
    return fig.get_suptitle().strip()


def _ax_title(ax):
    return " ".join(ax.get_title(loc).strip() for loc in ("left", "center", "right")).strip()


def _legend_labels(fig):
    legs = [a.get_legend() for a in fig.axes if a.get_legend() is not None] + list(fig.legends)
    return {t.get_text() for lg in legs for t in lg.get_texts()}


def _drawn_colors(fig, collections=True):
    """RGB of every line, outlined or filled patch, spine drawn in colour and non-colormapped collection
    (``collections=False``: collections skipped, where their colours are the data, e.g. points' RGB)."""
    out = []

    def add(c, lw=1.0):
        rgba = to_rgba(c)
        if rgba[3] > 0 and lw > 0:
            out.append(tuple(np.round(rgba[:3], 3)))

    for ax in fig.axes:
        if _is_colorbar(ax):
            continue
        for ln in ax.lines:
            add(ln.get_color(), ln.get_linewidth())
        for p in ax.patches:
            add(p.get_edgecolor(), p.get_linewidth())
            if p.get_fill():
                add(p.get_facecolor())
        for col in ax.collections if collections else []:
            if col.get_array() is not None:         # colour-mapped (a colormap, not a series colour)
                continue
            for c in col.get_facecolors():
                add(c)
        for s in ax.spines.values():
            if s.get_visible() and to_rgb(s.get_edgecolor()) != to_rgb(matplotlib.rcParams["axes.edgecolor"]):
                add(s.get_edgecolor(), s.get_linewidth())
    return out


def check_readable(fig, max_width=figures.MAX_WIDTH_IN, colors_are_data=False):
    assert fig.get_size_inches()[0] <= max_width + 1e-9, f"figure {fig.get_size_inches()[0]:.1f} in wide"
    data_axes = [a for a in fig.axes if _holds_data(a) and not _is_colorbar(a)]
    assert data_axes, "nothing drawn"
    for ax in data_axes:
        if _is_image_panel(ax):
            continue
        assert _label(ax, "x"), f"axes {_ax_title(ax)!r}: no x label"
        assert _label(ax, "y"), f"axes {_ax_title(ax)!r}: no y label"
        if hasattr(ax, "get_zlabel"):
            assert ax.get_zlabel().strip(), "3-D axes without a z label"
    for ax in fig.axes:
        if _is_colorbar(ax):
            assert ax.get_ylabel().strip() or ax.get_xlabel().strip(), "colour bar without a label"
    assert _fig_title(fig) or all(_ax_title(a) for a in data_axes), "neither a figure title nor one per axes"
    bad = [c for c in _drawn_colors(fig, collections=not colors_are_data) if c not in PALETTE_RGB]
    assert not bad, f"colours outside the colour-blind palette: {sorted(set(bad))}"


def _title_text(fig):
    return " | ".join([_fig_title(fig)] + [_ax_title(a) for a in fig.axes])


# -- colour-vision-deficiency simulation (Machado et al. 2009, severity 1) and CIELAB distance -----

_CVD = {
    "normal": np.eye(3),
    "protanopia": [[0.152286, 1.052583, -0.204868], [0.114503, 0.786281, 0.099216], [-0.003882, -0.048116, 1.051998]],
    "deuteranopia": [[0.367322, 0.860646, -0.227968], [0.280085, 0.672501, 0.047413],
                     [-0.011820, 0.042940, 0.968881]],
    "tritanopia": [[1.255528, -0.076749, -0.178779], [-0.078411, 0.930809, 0.147602], [0.004733, 0.691367, 0.303900]],
}


def _lab(linear_rgb):
    xyz = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]) @ linear_rgb
    xyz = xyz / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > 0.008856, np.cbrt(xyz), 7.787 * xyz + 16 / 116)
    return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])


def min_cvd_distance(c1, c2):
    """Smallest CIELAB distance between two colours as seen with normal vision and the three dichromacies."""
    def lin(c):
        c = np.asarray(to_rgb(c))
        return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    def seen(c, m):
        return _lab(np.clip(np.asarray(m) @ lin(c), 0, 1))
    return min(np.linalg.norm(seen(c1, m) - seen(c2, m)) for m in _CVD.values())


def test_cvd_distance_separates_red_green_only_in_normal_vision():
    # the check itself: pure red and green are far apart normally, close for a deuteranope
    assert min_cvd_distance("#ff0000", "#00ff00") < 40
    assert min_cvd_distance("#0173b2", "#0173b2") == pytest.approx(0)


# -- colours ---------------------------------------------------------------------------------------

def test_colors_come_from_the_colorblind_palette_and_pairs_stay_distinct():
    assert figures.PALETTE == sns.color_palette("colorblind").as_hex()
    for role, c in figures.COLORS.items():
        assert tuple(np.round(to_rgb(c), 3)) in PALETTE_RGB, role
    # positive vs negative rectangles: clearly distinct under every colour-vision deficiency
    assert min_cvd_distance(figures.COLORS["pos"], figures.COLORS["neg"]) > 60
    # the pairs the paper compares (Fig. 5/6: sae-reg vs sae+bnsae; Fig. 9: bnsae+bnsae vs sae+bnsae)
    assert min_cvd_distance(figures.COLORS["sae-reg"], figures.COLORS["sae+bnsae"]) > 25
    assert min_cvd_distance(figures.COLORS["bnsae+bnsae"], figures.COLORS["sae+bnsae"]) > 25
    assert min_cvd_distance(figures.COLORS["top-1"], figures.COLORS["top-5"]) > 25


def test_series_colors_distinct_method_colours_first():
    c = figures.series_colors(["sae-reg", "sae+bnsae:gate", "sae+bnsae", "sae+bnsae:input-mask", "paper sae-reg %"])
    assert c["sae-reg"] == figures.COLORS["sae-reg"] and c["sae+bnsae"] == figures.COLORS["sae+bnsae"]
    assert len(set(c.values())) == 5 and set(c.values()) <= set(figures.PALETTE)
    assert figures.series_colors(["x"], avoid=[figures.PALETTE[0]])["x"] != figures.PALETTE[0]
    assert len(set(figures.series_colors([f"s{k}" for k in range(10)]).values())) == 10


# -- image panels: rectangles, grasps, channels, grids, filters ------------------------------------

def _rect(x0, y0, w=40, h=20):
    return np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h]], float)


RGB = np.full((120, 160, 3), 200, np.uint8)
POS = np.stack([_rect(20, 20), _rect(60, 40)])
NEG = np.stack([_rect(90, 70)])


def test_draw_rectangles_roles_resolve_to_palette_and_labels():
    fig, ax = plt.subplots()
    figures.draw_rectangles(ax, POS, "top-5", lw=1.0)
    assert len(ax.patches) == 2 and len(ax.lines) == 2                    # thick p1->p2 edge per rectangle
    assert {p.get_edgecolor()[:3] for p in ax.patches} == {to_rgb(figures.COLORS["top-5"])}
    assert [p.get_label() for p in ax.patches][0] == figures.ROLE_LABELS["top-5"]
    figures.draw_rectangles(ax, NEG, "white", first_edge=False)            # a matplotlib colour is used as given
    assert to_rgb(ax.patches[-1].get_edgecolor()) == (1.0, 1.0, 1.0) and len(ax.lines) == 2
    assert not ax.get_legend_handles_labels()[1][1:]                     # no legend entry unless labelled


def test_show_grasps_ground_truth_fig5_legend_and_colours():
    fig, ax = plt.subplots(figsize=(5, 4))
    figures.show_grasps(ax, RGB, POS, NEG)
    check_readable(fig)
    assert not ax.axison and ax.images
    assert "Fig. 5" in ax.get_title()
    assert _legend_labels(fig) == {figures.ROLE_LABELS["pos"], figures.ROLE_LABELS["neg"]}
    assert "positive" in figures.ROLE_LABELS["pos"] and "negative" in figures.ROLE_LABELS["neg"]
    edge = {p.get_label(): to_rgb(p.get_edgecolor()) for p in ax.patches if p.get_label()}
    assert edge[figures.ROLE_LABELS["pos"]] == to_rgb(figures.COLORS["pos"])
    assert edge[figures.ROLE_LABELS["neg"]] == to_rgb(figures.COLORS["neg"])


def test_show_grasps_detections_keep_title_and_method_colours():
    fig, ax = plt.subplots(figsize=(5, 4))
    tops = {"sae+bnsae": POS[0], "sae-reg": POS[1], "other": NEG[0]}
    figures.show_grasps(ax, RGB, detections=tops, title="top-1 per method")
    check_readable(fig)
    assert ax.get_title() == "top-1 per method"
    assert _legend_labels(fig) == set(tops)
    edge = {p.get_label(): p.get_edgecolor()[:3] for p in ax.patches}
    assert edge["sae+bnsae"] == to_rgb(figures.COLORS["sae+bnsae"])
    assert edge["sae-reg"] == to_rgb(figures.COLORS["sae-reg"])
    assert len(set(edge.values())) == 3
    fig2, ax2 = plt.subplots()
    figures.show_grasps(ax2, RGB, detections={"sae+bnsae": POS[0]})
    assert "Fig. 5 (d-f)" in ax2.get_title() and ax2.get_legend() is None      # one series: no legend
    figures.show_grasps(ax2, RGB, POS, legend=True)
    assert ax2.get_legend() is not None


def test_show_grasps_detection_avoids_the_truth_colours():
    fig, ax = plt.subplots()
    figures.show_grasps(ax, RGB, POS, NEG, detections={"sae-l1": POS[0]})    # sae-l1's own colour is neg's
    edge = {p.get_label(): to_rgb(p.get_edgecolor()) for p in ax.patches}
    assert edge["sae-l1"] not in {to_rgb(figures.COLORS["pos"]), to_rgb(figures.COLORS["neg"])}
    assert "Fig. 5" in ax.get_title()


def test_crop_to_zooms_with_image_y_axis_down():
    fig, ax = plt.subplots()
    ax.imshow(RGB)
    figures.crop_to(ax, POS, margin=10, shape=RGB.shape[:2])
    assert ax.get_xlim() == (10, 110) and ax.get_ylim() == (70, 10)


@pytest.mark.parametrize("with_mask", [False, True])
def test_show_channels_fits_the_column(with_mask):
    x = np.random.default_rng(0).normal(size=D)
    fig = figures.show_channels(x, np.random.default_rng(1).uniform(size=D) if with_mask else None)
    check_readable(fig)
    assert len(fig.axes) == len(CHANNELS) * (2 if with_mask else 1)
    assert all(not a.axison for a in fig.axes)
    assert "feature channels" in _fig_title(fig) and ("masks" in _fig_title(fig)) == with_mask
    assert all(name in fig.axes[c].get_title() for c, name in enumerate(CHANNELS))
    assert figures.show_channels(x, title="test input").get_suptitle() == "test input"


def test_input_grid_borders_and_legend_say_positive_negative():
    X = np.random.default_rng(0).normal(size=(10, D))
    y = np.array([1, 0] * 5)
    fig = figures.input_grid(X, y, channel=1, n=10, title="network inputs, channel Y")
    check_readable(fig)
    assert _fig_title(fig) == "network inputs, channel Y"
    assert _legend_labels(fig) == {figures.ROLE_LABELS["pos"], figures.ROLE_LABELS["neg"]}
    panels = [a for a in fig.axes if a.images]
    assert len(panels) == 10 and sum(not a.axison for a in fig.axes) == 16 - 10
    for a, lab in zip(panels, y):
        assert to_rgb(a.spines["top"].get_edgecolor()) == to_rgb(figures.COLORS["pos" if lab else "neg"])
    assert "channel Y" in _fig_title(figures.input_grid(X, channel=1, n=10))
    assert not figures.input_grid(X, channel=1, n=10).legends                # no labels: no legend


def test_show_filters_rows_labelled_by_unit():
    W = np.random.default_rng(0).normal(size=(5, D))
    fig = figures.show_filters(W, n=4)
    check_readable(fig)
    assert "layer-1 filters" in _fig_title(fig) and "4 hidden units" in _fig_title(fig)
    assert [fig.axes[j * len(CHANNELS)].get_ylabel() for j in range(4)] == [f"unit {j}" for j in range(4)]
    assert figures.show_filters(W, n=2, title="layer-1 filters, sae-reg").get_suptitle() == "layer-1 filters, sae-reg"


# -- plots -----------------------------------------------------------------------------------------

def _panels(reading="literal", h=12):
    g = np.random.default_rng(0)
    a = g.normal(size=(2, h))
    m = 1 / (1 + np.exp(-g.normal(size=(2, h))))
    return {"pre_mask": a, "mask": m, "masked": m * a, "output": 1 / (1 + np.exp(-m * a)), "reading": reading}


@pytest.mark.parametrize("reading", ["literal", "input-filter"])
def test_mask_panels_figure_is_fig3(reading):
    fig = figures.mask_panels_figure(_panels(reading), case=1)
    check_readable(fig)
    assert _fig_title(fig).startswith(f"Fig. 3 ({reading} reading)")
    assert len(fig.axes) == 4 and all(a.get_ylabel() for a in fig.axes)
    assert fig.axes[-1].get_xlabel() == "layer-2 unit (index)"
    assert fig.axes[1].get_ylabel() == "mask M (0-1)"
    (bars,) = fig.axes[0].patches                      # one step patch: a bar of width 1 per unit
    data = bars.get_data()
    np.testing.assert_allclose(data.values, _panels(reading)["pre_mask"][1])
    np.testing.assert_allclose(data.edges, np.arange(13) - 0.5)
    fig = figures.mask_panels_figure(_panels(), 0, title="Fig. 3 (literal reading): test case 7")
    assert _fig_title(fig) == "Fig. 3 (literal reading): test case 7"


def _acts(names, n=200):
    g = np.random.default_rng(0)
    return {name: g.beta(0.5 + k, 2, size=(n // 10, 10)) for k, name in enumerate(names)}


def test_sparsity_histograms_fig7_one_colour_per_layer():
    acts = _acts(["SAE layer", "BN-SAE layer"])
    fig = figures.sparsity_histograms(acts)
    check_readable(fig)
    assert "Fig. 7" in _title_text(fig)
    assert _legend_labels(fig) == set(acts)
    ax = fig.axes[0]
    assert len({p.get_facecolor()[:3] for p in ax.patches}) == 2
    assert "(0-1)" in ax.get_xlabel() and "count" in ax.get_ylabel()


@pytest.mark.parametrize("n_readings, grid", [(1, (1, 1)), (3, (1, 3)), (4, (2, 2)), (5, (2, 3))])
def test_sparsity_histogram_panels_grid_fits_the_column(n_readings, grid):
    ref = "SAE layer (sae-reg)"
    acts = _acts([ref] + [f"BN-SAE layer (r{k})" for k in range(n_readings)])
    fig = figures.sparsity_histogram_panels(acts, ref, title="Fig. 7: layer-2 activations, 20 test cases")
    check_readable(fig)
    assert _fig_title(fig) == "Fig. 7: layer-2 activations, 20 test cases"
    axes = fig.axes
    assert len(axes) == grid[0] * grid[1]
    drawn = [a for a in axes if a.patches]
    assert len(drawn) == n_readings and all(not a.axison for a in axes if not a.patches)
    for a, name in zip(drawn, list(acts)[1:]):
        assert {t.get_text() for t in a.get_legend().get_texts()} == {ref, name}
        assert name in a.get_title() and a.get_xlabel() == "activation value (0-1)"
    assert _label(drawn[-1], "y") == "number of activations (count)"


def _curves(variants=("sae-reg", "sae+bnsae", "sae+bnsae:gate", "sae+bnsae:input-mask", "sae+bnsae:input-filter")):
    rows = []
    for k, v in enumerate(variants):
        for s in range(1, 6):
            rows.append({"variant": v, "step": s, "train_acc": 0.5 + 0.08 * s, "test_acc": 0.5 + 0.05 * s + 0.01 * k})
    return pd.DataFrame(rows)


def test_learning_curves_fig8_in_percent_with_distinct_colours():
    df = _curves()
    fig = figures.learning_curves_figure(df)
    check_readable(fig)
    assert _fig_title(fig).startswith("Fig. 8")
    left, right = fig.axes[:2]
    assert left.get_ylabel() == "accuracy (%)" and "iteration" in left.get_xlabel()
    assert "training" in left.get_title() and "test" in right.get_title()
    assert set(df.variant) <= _legend_labels(fig)
    lines = [ln for ln in left.lines if len(ln.get_xdata()) == 5]
    assert len(lines) == 5 and len({ln.get_color() for ln in lines}) == 5
    assert len({ln.get_linestyle() for ln in lines}) > 1                    # dash patterns differ too
    np.testing.assert_allclose(sorted(np.max(ln.get_ydata()) for ln in lines), [90.0] * 5)   # fractions -> %
    handles, labels = left.get_legend_handles_labels()
    legend_color = {lab: to_rgb(h.get_color()) for h, lab in zip(handles, labels)}
    assert legend_color["sae-reg"] == to_rgb(figures.COLORS["sae-reg"])
    assert legend_color["sae+bnsae"] == to_rgb(figures.COLORS["sae+bnsae"])
    assert {to_rgb(ln.get_color()) for ln in lines} == {legend_color[v] for v in df.variant.unique()}
    assert figures.learning_curves_figure(df, title="Fig. 8, seed 3").get_suptitle() == "Fig. 8, seed 3"


def test_threshold_curve_figure_labels_and_current_tau():
    curve = pd.DataFrame({"tau": [0.0, 0.5, 0.9], "accuracy": [0.9, 0.85, 0.6], "sparsity": [0.0, 0.4, 0.9]})
    fig = figures.threshold_curve_figure(curve, tau=0.5)
    check_readable(fig)
    ax = fig.axes[0]
    assert "tau" in ax.get_title() and "tau" in ax.get_xlabel()
    assert _legend_labels(fig) == {"test accuracy", "mask sparsity (share zeroed)", "current tau = 0.50"}
    fig.suptitle("literal reading")                                   # notebook 04 adds the reading on top
    assert ax.get_title() and _fig_title(fig) == "literal reading"
    fig = figures.threshold_curve_figure(curve, title="gate reading")
    assert fig.axes[0].get_title() == "gate reading" and len(_legend_labels(fig)) == 2


def _iou_table(methods, objects=("Banana", "Shovel", "Shoe")):
    g = np.random.default_rng(0)
    t = pd.DataFrame({m: g.uniform(10, 60, len(objects)) for m in methods}, index=list(objects))
    for m in methods:
        t[f"paper {m} %"] = g.uniform(10, 60, len(objects))
    t.index.name = "object"
    return t


@pytest.mark.parametrize("methods, fig_no", [(["sae-reg", "sae+bnsae"], 6), (["bnsae+bnsae", "sae+bnsae"], 9)])
def test_iou_bars_default_title_names_the_figure(methods, fig_no):
    t = _iou_table(methods)
    paper = [f"paper {m} %" for m in methods]
    fig = figures.iou_bars(t, methods, paper)
    check_readable(fig)
    ax = fig.axes[0]
    assert ax.get_title().startswith(f"Fig. {fig_no}:")
    assert "IoU (%)" in ax.get_ylabel() and ax.get_xlabel() == "object"
    assert _legend_labels(fig) == set(methods) | set(paper) | {"25% (rectangle metric)"}
    # ours solid and the paper's hatched, in the same method colour; the methods distinct
    bars = {c.get_label(): c for c in ax.containers}
    for m in methods:
        ours, theirs = bars[m].patches[0], bars[f"paper {m} %"].patches[0]
        assert to_rgb(ours.get_facecolor()) == to_rgb(figures.COLORS[m])
        assert to_rgb(theirs.get_edgecolor()) == to_rgb(figures.COLORS[m]) and theirs.get_hatch()
        assert ours.get_facecolor()[3] == 1.0 and theirs.get_facecolor()[3] < 1.0
    assert figures.COLORS[methods[0]] != figures.COLORS[methods[1]]
    fig = figures.iou_bars(t, methods, paper, title=f"Fig. {fig_no}: top-1 IoU per object (search-trained)")
    assert fig.axes[0].get_title() == f"Fig. {fig_no}: top-1 IoU per object (search-trained)"


def test_iou_bars_many_objects_unknown_methods_stay_within_palette_and_width():
    objects = [f"object {k}" for k in range(12)]
    t = _iou_table(["ours", "sae+bnsae (mined detector)"], objects)
    fig = figures.iou_bars(t, ["ours", "sae+bnsae (mined detector)"])
    check_readable(fig)
    assert fig.get_size_inches()[0] == figures.MAX_WIDTH_IN
    colors = {c.get_label(): to_rgb(c.patches[0].get_facecolor()) for c in fig.axes[0].containers}
    assert len(set(colors.values())) == 2


@pytest.mark.parametrize("with_colors", [False, True])
def test_point_cloud_figure_axes_in_metres(with_colors):
    g = np.random.default_rng(0)
    pts = g.normal(size=(500, 3))
    pts[0] = np.nan
    fig = figures.point_cloud_figure(pts, g.uniform(size=(500, 3)) if with_colors else None, n=100, title="pcd0100r")
    check_readable(fig, colors_are_data=with_colors)                 # given colours are the points' RGB
    ax = fig.axes[0]
    assert all("(m)" in s for s in (ax.get_xlabel(), ax.get_ylabel(), ax.get_zlabel()))
    assert _fig_title(fig) == "pcd0100r" and "100 of 499" in ax.get_title()
    cbars = [a for a in fig.axes if _is_colorbar(a)]
    assert len(cbars) == (0 if with_colors else 1)
    if cbars:
        assert "(m)" in cbars[0].get_ylabel()


def test_saturation_figure_both_panels_labelled():
    g = np.random.default_rng(0)
    prob = np.concatenate([np.ones(30, np.float32), g.uniform(size=20).astype(np.float32)])
    fig = figures.saturation_figure(prob, g.normal(size=50), title="pcd0100r: paper-protocol evaluator")
    check_readable(fig)
    assert _fig_title(fig) == "pcd0100r: paper-protocol evaluator"
    assert "30 of 50 are exactly 1.0" in fig.axes[0].get_title()
    assert all(a.get_ylabel() for a in fig.axes)


def test_check_readable_catches_the_faults():
    # the checker itself fails a figure with the default colour cycle, no labels, or too wide
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([0, 1], color="red")
    ax.set_title("t")
    with pytest.raises(AssertionError, match="x label"):
        check_readable(fig)
    ax.set_xlabel("x"), ax.set_ylabel("y")
    with pytest.raises(AssertionError, match="colour-blind palette"):
        check_readable(fig)
    ax.lines[0].set_color(figures.PALETTE[0])
    check_readable(fig)
    fig.set_size_inches(12, 4)
    with pytest.raises(AssertionError, match="wide"):
        check_readable(fig)


# -- the mask-threshold explorer's figures ---------------------------------------------------------

def test_explorer_figures_are_fig3_and_the_threshold_curve(monkeypatch, one_torch_thread):
    from bnsae import widgets
    from bnsae.models import build_model
    g = torch.Generator().manual_seed(0)
    m = build_model("sae+bnsae", in_features=42, hidden=(12, 10), generator=g)
    x = torch.randn(64, 42, generator=g)
    m.train()
    with torch.no_grad():
        for _ in range(5):
            m(x)
    m.eval()
    y = (x[:, 0] > 0).long()
    shown = []
    monkeypatch.setattr(widgets, "display", shown.append)
    ui = widgets.mask_threshold_explorer(m, x, y, cases=[0, 1], taus=[0, .5])
    shown.clear()
    ui.children[0].value = 0.5
    assert ui.result["tau"] == pytest.approx(0.5) and hasattr(ui, "curves") and hasattr(ui, "curve")
    panels, curve = shown
    check_readable(panels)
    check_readable(curve)
    assert _fig_title(panels).startswith("Fig. 3 (literal reading): test case 0")
    assert "tau = 0.50" in _fig_title(panels)
    assert "current tau = 0.50" in _legend_labels(curve) and "literal reading" in curve.axes[0].get_title()


# -- where the true grasp ranks (issue 39, item 4) ------------------------------------------------

def _rank_rows():
    """Hand-made per-image rows: ranks (0-based) on every bin edge, -1 (none correct) and another detector."""
    a = [0, 0, 1, 4, 5, 19, 20, 99, 100, 299, 300, 1000, -1, -1, 0, 2]        # 16 images of method a
    b = [0, -1, 7]                                                            # 3 images of sae-reg
    rows = [{"method": "sae+bnsae", "detector": "mined", "first_correct_rank": r} for r in a]
    rows += [{"method": "sae-reg", "detector": "mined", "first_correct_rank": r} for r in b]
    return pd.DataFrame(rows)


def test_rank_table_counts_by_hand_on_the_bin_edges():
    t = figures.rank_table(_rank_rows(), ["sae+bnsae", "sae-reg"])
    assert list(t.index) == ["1 (top-1)", "2-5", "6-20", "21-100", "101-300", "> 300",
                             "none correct (ceiling missed)"]
    # rank 1: 0, 0, 0; 2-5: 1, 4, 2; 6-20: 5, 19; 21-100: 20, 99; 101-300: 100, 299; > 300: 300, 1000; none: -1, -1
    assert t["sae+bnsae: images"].tolist() == [3, 3, 2, 2, 2, 2, 2]
    assert t["sae-reg: images"].tolist() == [1, 0, 1, 0, 0, 0, 1]
    np.testing.assert_allclose(t["sae+bnsae: %"], 100 * np.array([3, 3, 2, 2, 2, 2, 2]) / 16)
    cum = t["sae+bnsae: cumulative %"].to_numpy()
    np.testing.assert_allclose(cum[:-1], 100 * np.array([3, 6, 8, 10, 12, 14]) / 16)   # top-1, top-5, ..., ceiling
    assert np.isnan(cum[-1])
    np.testing.assert_allclose(t["sae-reg: cumulative %"].iloc[[0, 1, 5]], [100 / 3, 100 / 3, 200 / 3])


def test_rank_table_other_edges_and_bad_input():
    t = figures.rank_table(_rank_rows(), ["sae-reg"], edges=(5, 10))
    assert list(t.index) == ["1-5", "6-10", "> 10", "none correct (ceiling missed)"]
    assert t["sae-reg: images"].tolist() == [1, 1, 0, 1]
    rows = _rank_rows()
    two = pd.concat([rows, rows.assign(detector="paper")], ignore_index=True)
    with pytest.raises(ValueError, match="several detectors"):
        figures.rank_table(two, ["sae+bnsae"])
    with pytest.raises(ValueError, match="first_correct_rank"):
        figures.rank_table(rows.drop(columns="first_correct_rank"), ["sae+bnsae"])
    with pytest.raises(ValueError, match="no per-image rows"):
        figures.rank_table(rows, ["bnsae+bnsae"])
    with pytest.raises(ValueError, match=">= -1"):
        figures.rank_table(rows.assign(first_correct_rank=-2), ["sae+bnsae"])
    with pytest.raises(ValueError, match="increasing"):
        figures.rank_table(rows, edges=(5, 5))


def test_rank_histogram_bars_are_the_shares_in_method_colours():
    rows = _rank_rows()
    fig = figures.rank_histogram(rows, ["sae+bnsae", "sae-reg"], protocol="object-wise folds, mined evaluator")
    check_readable(fig)
    ax = fig.axes[0]
    assert ax.get_title() == "Where the true grasp ranks: object-wise folds, mined evaluator"
    assert "(%)" in ax.get_ylabel() and "rank" in ax.get_xlabel()
    assert _legend_labels(fig) == {"sae+bnsae (16 images)", "sae-reg (3 images)"}
    bars = {c.get_label(): c for c in ax.containers}
    t = figures.rank_table(rows, ["sae+bnsae", "sae-reg"])
    for m, lab in (("sae+bnsae", "sae+bnsae (16 images)"), ("sae-reg", "sae-reg (3 images)")):
        np.testing.assert_allclose([p.get_height() for p in bars[lab].patches], t[f"{m}: %"])
        assert {to_rgb(p.get_facecolor()) for p in bars[lab].patches} == {to_rgb(figures.COLORS[m])}
    assert [tk.get_text().replace("\n", " ") for tk in ax.get_xticklabels()] == list(t.index)
