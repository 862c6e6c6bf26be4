"""ipywidgets explorers; the computation lives in :mod:`bnsae.experiments.bn_mask`.

:func:`mask_threshold_explorer` is the notebook's mask-threshold explorer: a
slider for ``tau`` (mask entries below it set to 0 before eq. 10) and a choice
of test case. Each change redraws the Fig. 3 panels of that case and the
readouts (share of active mask entries, test accuracy of the thresholded
model) beside the accuracy/sparsity curve. Given several models (one per
reading of eqs. 5-10, ``{reading: model}``), a third control chooses the
reading. The returned ``interactive`` can be driven from code
(``ui.children[0].value = 0.5``; children: tau, case, reading), which calls
the update synchronously and leaves the readout in ``ui.result``;
``ui.curves`` holds each reading's accuracy/sparsity curve (``ui.curve``:
the first reading's).
"""
from __future__ import annotations

import ipywidgets as widgets
import matplotlib.pyplot as plt
from IPython.display import display

from .experiments.bn_mask import mask_panels, threshold_curve, threshold_readout
from .figures import mask_panels_figure, threshold_curve_figure


def mask_threshold_explorer(model, x_test, y_test, cases=(0, 1, 2, 3), taus=None, show_plots: bool = True):
    """Build the explorer for one model or ``{reading: model}``; ``ui.result`` holds the last readout."""
    models = dict(model) if isinstance(model, dict) else {getattr(model.layer2, "reading", "literal"): model}
    curves = {r: threshold_curve(m, x_test, y_test, taus) for r, m in models.items()}
    cases = list(cases)
    readings = list(models)

    def update(tau=0.0, case=cases[0], reading=readings[0]):
        m = models[reading]
        readout = threshold_readout(m, x_test, y_test, tau)
        readout["case"] = int(case)
        readout["reading"] = reading
        if show_plots:
            panels = mask_panels(m, x_test, [case], tau=tau)
            fig = mask_panels_figure(panels, 0, title=f"Fig. 3 ({reading} reading): test case {case}, "
                                                      f"mask entries below tau = {tau:.2f} set to 0")
            display(fig)
            plt.close(fig)
            fig = threshold_curve_figure(curves[reading], tau, title=f"{reading} reading: test accuracy and "
                                                                     f"BN-mask sparsity against tau")
            display(fig)
            plt.close(fig)
        print(f"{reading}, tau = {tau:.2f}: active mask entries {100 * readout['active_share']:.1f}%, "
              f"test accuracy {100 * readout['accuracy']:.2f}%")
        return readout

    ui = widgets.interactive(
        update,
        tau=widgets.FloatSlider(value=0.0, min=0.0, max=0.95, step=0.05, description="tau",
                                continuous_update=False),
        case=widgets.Dropdown(options=cases, value=cases[0], description="test case"),
        reading=widgets.Dropdown(options=readings, value=readings[0], description="reading"))
    ui.curves = curves
    ui.curve = curves[readings[0]]
    return ui
