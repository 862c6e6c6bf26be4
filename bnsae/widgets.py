"""ipywidgets explorers; the computation lives in :mod:`bnsae.experiments.bn_mask`.

:func:`mask_threshold_explorer` is the notebook's mask-threshold explorer: a
slider for ``tau`` (mask entries below it set to 0 before eq. 10) and a choice
of test case. Each change redraws the Fig. 3 panels of that case and the
readouts (share of active mask entries, test accuracy of the thresholded
model) beside the accuracy/sparsity curve. The returned ``interactive`` can be
driven from code (``ui.children[0].value = 0.5``), which calls the update
synchronously and leaves the readout in ``ui.result``.
"""
from __future__ import annotations

import ipywidgets as widgets
import matplotlib.pyplot as plt
from IPython.display import display

from .experiments.bn_mask import mask_panels, threshold_curve, threshold_readout
from .figures import mask_panels_figure, threshold_curve_figure


def mask_threshold_explorer(model, x_test, y_test, cases=(0, 1, 2, 3), taus=None, show_plots: bool = True):
    """Build the explorer; ``ui.result`` holds the last readout dict."""
    curve = threshold_curve(model, x_test, y_test, taus)
    cases = list(cases)

    def update(tau=0.0, case=cases[0]):
        readout = threshold_readout(model, x_test, y_test, tau)
        readout["case"] = int(case)
        if show_plots:
            panels = mask_panels(model, x_test, [case], tau=tau)
            fig = mask_panels_figure(panels, 0, title=f"test case {case}, tau = {tau:.2f}")
            display(fig)
            plt.close(fig)
            fig = threshold_curve_figure(curve, tau)
            display(fig)
            plt.close(fig)
        print(f"tau = {tau:.2f}: active mask entries {100 * readout['active_share']:.1f}%, "
              f"test accuracy {100 * readout['accuracy']:.2f}%")
        return readout

    ui = widgets.interactive(
        update,
        tau=widgets.FloatSlider(value=0.0, min=0.0, max=0.95, step=0.05, description="tau",
                                continuous_update=False),
        case=widgets.Dropdown(options=cases, value=cases[0], description="test case"))
    ui.curve = curve
    return ui
