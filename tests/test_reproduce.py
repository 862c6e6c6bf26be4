"""`reproduce`: executes notebooks with the run's environment, collects artifacts, writes REPORT.md."""
import json

import nbformat
import pytest
from nbformat.v4 import new_code_cell, new_notebook


def _nb(path, code):
    nb = new_notebook(cells=[new_code_cell(code)])
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbformat.write(nb, path)
    return path


@pytest.mark.real_data
def test_reproduce_runs_notebooks_and_writes_report(tmp_path, real_root):
    from bnsae.reproduce import reproduce
    nbdir = tmp_path / "nbs"
    nbdir.mkdir()
    _nb(nbdir / "01_a.ipynb", """
import os, pandas as pd, matplotlib; matplotlib.use("Agg"); import matplotlib.pyplot as plt
from bnsae import artifacts, config
assert config.profile().name == "ci" and os.environ["BNSAE_DATA"].endswith("cornell")
t = pd.DataFrame({"method": ["shape", "sae-reg", "sae+bnsae"], "accuracy_%": [80.0, 90.0, 93.0],
                  "std_%": [0.1, 0.2, 0.3], "shape_hard_accuracy_%": [0.0, 50.0, 60.0], "paper_%": [None, 93.7, 95.51]})
t["difference_pp"] = t["accuracy_%"] - t["paper_%"]
artifacts.save_table(t, "table1_recognition")
fig, ax = plt.subplots(); ax.plot([0, 1]); artifacts.save_figure(fig, "fig8_learning_curves")
""")
    _nb(nbdir / "02_b.ipynb", "print('second notebook')")
    out = reproduce(data=real_root, profile="ci", out=tmp_path / "out", progress=False,
                    notebooks=sorted(nbdir.glob("*.ipynb")))
    report = (out / "REPORT.md").read_text()
    assert "SAE+BN-SAE beats the two-layer SAE by 3.00 points" in report
    assert "![fig8_learning_curves](figures/fig8_learning_curves.png)" in report
    assert "| 01_a |" in report and "| 02_b |" in report
    assert "61 images, 16 objects, 295 positive" in report
    assert (out / "tables" / "table1_recognition.csv").exists()
    executed = nbformat.read(out / "notebooks" / "02_b.ipynb", as_version=4)
    assert executed.cells[0].outputs[0]["text"].strip() == "second notebook"
    facts = json.loads((out / "facts" / "run.json").read_text())
    assert facts["profile"] == "ci" and [s["step"] for s in facts["steps"]] == ["01_a", "02_b"]
    peak = facts["matmul_peak_gflops"]
    assert peak["n"] == 2048 and peak["start"] > 0 and peak["end"] > 0
    assert all(s["peak_gflops"] > 0 for s in facts["steps"])
    assert f"GFLOP/s at the start, {peak['end']:.0f} at the end" in report


@pytest.mark.real_data
def test_reproduce_stops_on_a_failing_notebook(tmp_path, real_root):
    from bnsae.reproduce import NotebookFailed, reproduce
    nbdir = tmp_path / "nbs"
    nbdir.mkdir()
    _nb(nbdir / "01_bad.ipynb", "raise RuntimeError('boom')")
    with pytest.raises(NotebookFailed, match="01_bad.ipynb failed.*RuntimeError: boom"):
        reproduce(data=real_root, profile="ci", out=tmp_path / "out", progress=False,
                  notebooks=sorted(nbdir.glob("*.ipynb")))
    assert (tmp_path / "out" / "notebooks" / "01_bad.ipynb").exists()      # the failure is inspectable
    assert not (tmp_path / "out" / "REPORT.md").exists()


def test_report_scales_each_steps_seconds_by_the_peak_measured_around_it():
    """A step's reference seconds are its seconds x (mean of the peaks before and after it) / 344:
    a machine twice the reference's peak takes half the reference's time; the time outside the steps
    scales by the first peak."""
    from bnsae import report
    assert report._reference_scale(688.0) == pytest.approx(2.0)
    assert report._scaled(10.0, 2.0) == "20.0"
    assert report._reference_scale(None) is None and report._scaled(10.0, None) == "n/a"
    facts = {"steps": [{"step": "01_a", "seconds": 10.0, "peak_gflops": 172.0},
                       {"step": "02_b", "seconds": 4.0, "peak_gflops": 688.0}],
             "wall_seconds": 20.0, "matmul_peak_gflops": {"start": 344.0, "end": 600.0, "n": 2048}}
    per, wall = report.reference_seconds(facts)
    assert per == pytest.approx([5.0, 8.0]) and wall == pytest.approx(5.0 + 8.0 + 6.0)
    table = report._steps_table(facts)
    assert "| 01_a | 10.0 | 172 | 5.0 |" in table and "| 02_b | 4.0 | 688 | 8.0 |" in table
    facts["steps"][1].pop("peak_gflops")
    per, wall = report.reference_seconds(facts)
    assert per[1] is None and wall is None and "| 02_b | 4.0 | n/a | n/a |" in report._steps_table(facts)
    assert "not measured" in report._peak_line(None)


def test_matmul_peak_is_a_positive_rate():
    from bnsae.timing import matmul_peak_gflops
    assert 0.1 < matmul_peak_gflops(n=256, seconds=0.2, device="cpu") < 1e6
