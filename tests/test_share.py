"""A run to share: REPORT.html (figures embedded), notebook HTML pages, the kernel's progress in the terminal."""
import base64
import json

import nbformat
import pytest
from nbformat.v4 import new_code_cell, new_notebook

PNG = base64.b64decode("iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg==")


def test_report_html_is_self_contained(tmp_path):
    from bnsae.html import write_report_html
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "fig3_mask.png").write_bytes(PNG)
    md = "# bnsae reproduction report\n\n| method | accuracy |\n|---|---|\n| sae+bnsae | 93.1 |\n\n" \
         "![fig3_mask](figures/fig3_mask.png)\n"
    (tmp_path / "REPORT.md").write_text(md)
    page = write_report_html(tmp_path).read_text()
    assert "<table>" in page and "<td>sae+bnsae</td>" in page
    assert 'src="data:image/png;base64,' + base64.b64encode(PNG).decode() in page
    assert 'src="figures/' not in page and "<title>bnsae reproduction report</title>" in page
    assert (tmp_path / "REPORT.md").read_text() == md          # the Markdown keeps its relative links


def test_report_html_names_a_missing_figure(tmp_path):
    from bnsae.html import write_report_html
    (tmp_path / "REPORT.md").write_text("![gone](figures/gone.png)\n")
    with pytest.raises(FileNotFoundError, match="gone.png: image referenced by the report is missing"):
        write_report_html(tmp_path)
    with pytest.raises(FileNotFoundError, match="REPORT.md: no report"):
        write_report_html(tmp_path / "nowhere")


@pytest.mark.real_data
def test_reproduce_shows_kernel_progress_and_writes_html(tmp_path, real_root, capsys, monkeypatch):
    from bnsae import reproduce as rp
    monkeypatch.setattr(rp, "SILENCE_NOTE_S", 2.0)
    nbdir = tmp_path / "nbs"
    nbdir.mkdir()
    nb = new_notebook(cells=[
        new_code_cell("import time\nfrom tqdm.auto import tqdm\nfor i in tqdm(range(4), desc='inner work'):\n"
                      "    time.sleep(0.3)"),
        new_code_cell("import matplotlib; matplotlib.use('Agg'); import matplotlib.pyplot as plt\n"
                      "from bnsae import artifacts\nfig, ax = plt.subplots(); ax.plot([0, 1])\n"
                      "artifacts.save_figure(fig, 'fig8_learning_curves')"),
        new_code_cell("time.sleep(7)")])
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbformat.write(nb, nbdir / "01_a.ipynb")
    out = rp.reproduce(data=real_root, profile="ci", out=tmp_path / "out", progress=True,
                       notebooks=[nbdir / "01_a.ipynb"])
    err = capsys.readouterr().err
    assert "inner work: 100%" in err                            # the kernel's bar, in the terminal
    assert "01_a: cell 2 still running" in err                  # a quiet cell is never silent
    executed = nbformat.read(out / "notebooks" / "01_a.ipynb", as_version=4)
    assert not any(o.get("output_type") == "display_data" and "application/vnd.jupyter.widget-view+json" in o.get("data", {})
                   for c in executed.cells for o in c.get("outputs", []))
    page = (out / "notebooks" / "01_a.html").read_text()
    assert "inner work" in page
    assert "<html" in page and ">sleep<" in page                 # the code, highlighted
    report = (out / "REPORT.html").read_text()
    assert "data:image/png;base64," in report and 'src="figures/' not in report
    assert "![fig8_learning_curves](figures/fig8_learning_curves.png)" in (out / "REPORT.md").read_text()
    facts = json.loads((out / "facts" / "run.json").read_text())
    assert len(facts["lock"]["sha256"]) == 64
    assert facts["lock"]["sha256"][:16] in (out / "REPORT.md").read_text()
