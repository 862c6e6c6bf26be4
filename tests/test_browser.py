"""The notebooks as a user meets them: JupyterLab in headless Chromium (``bash scripts/run.sh test-browser``).

Starts JupyterLab with the repo's ``nbconfig/`` on a free loopback port, serving a copy of the
notebooks (so nothing the browser does can save outputs into the committed ones), and drives the
system Chromium with Playwright: notebook 04 on the CI profile runs every cell without an error,
its mask-threshold explorer renders a slider and a case chooser, dragging the slider changes the
readout and redraws the panels, and figures appear; notebook 09 draws its score heat map. It
catches what nbclient cannot: a missing or mismatched widgets front end, a kernel the lab does not
start, a notebook that only works headless. Screenshots go to ``results/browser-test/`` (or
``$BNSAE_BROWSER_SHOTS``); the test prints the folder. Deselected from the main run (marker
``browser``); skipped only when no Chromium executable is found.
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

pytestmark = pytest.mark.browser

REPO = Path(__file__).resolve().parents[1]
CELL_TIMEOUT_MS = 240_000


def _chromium() -> str | None:
    for cand in (os.environ.get("BNSAE_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if cand and shutil.which(cand):
            return shutil.which(cand)
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def shots() -> Path:
    folder = Path(os.environ.get("BNSAE_BROWSER_SHOTS", REPO / "results" / "browser-test"))
    folder.mkdir(parents=True, exist_ok=True)
    print(f"browser-test screenshots: {folder}")
    return folder


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A JupyterLab server as ``scripts/run.sh lab`` starts it, on a free port; stopped afterwards."""
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium executable (chromium, chromium-browser, google-chrome or $BNSAE_CHROMIUM): "
                    "install Debian's 'chromium' package (bash scripts/run.sh test-browser does so as root)")
    tmp = tmp_path_factory.mktemp("lab")
    root = tmp / "root"
    (root / "notebooks").mkdir(parents=True)
    for name in ("04_bn_mask.ipynb", "09_detection.ipynb"):
        shutil.copy(REPO / "notebooks" / name, root / "notebooks" / name)
    port, token = _free_port(), os.urandom(16).hex()
    env = dict(os.environ, JUPYTER_CONFIG_DIR=str(REPO / "nbconfig"), JUPYTER_PATH=str(REPO / "nbconfig"),
               JUPYTER_PREFER_ENV_PATH="0", BNSAE_PROFILE=os.environ.get("BNSAE_PROFILE", "ci"),
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    env.pop("BNSAE_OUT", None)
    cmd = [sys.executable, "-m", "jupyter", "lab", f"--port={port}", "--ServerApp.port_retries=0",
           f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={root}",
           "--LabApp.expose_app_in_browser=True",
           f"--LabApp.user_settings_dir={tmp / 'user-settings'}", f"--LabApp.workspaces_dir={tmp / 'ws'}"]
    if os.geteuid() == 0:
        cmd.append("--allow-root")
    log = open(tmp / "server.log", "w")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=root)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                with urllib.request.urlopen(f"{base}/api/kernelspecs?token={token}", timeout=5) as r:
                    specs = json.load(r)
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    pytest.fail(f"JupyterLab did not start (exit {proc.poll()}); log: {tmp / 'server.log'}:\n"
                                + (tmp / "server.log").read_text()[-3000:])
                time.sleep(0.5)
        yield {"base": base, "token": token, "specs": specs, "chromium": exe, "log": tmp / "server.log"}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


@pytest.fixture(scope="module")
def page(lab):
    from playwright.sync_api import sync_playwright
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=lab["chromium"], headless=True,
                                     args=["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"])
        pg = browser.new_page(viewport={"width": 1400, "height": 2600})
        pg.set_default_timeout(60_000)
        yield pg
        browser.close()


# JavaScript run in the page against JupyterLab's application object (exposed by
# --LabApp.expose_app_in_browser); the notebook model is the truth, the DOM is what a user sees.
_NB = "window.jupyterapp.shell.currentWidget"
_STATE = f"""() => {{
  const nb = {_NB};
  const cells = [];
  for (const c of nb.content.model.cells) {{
    if (c.type !== 'code') continue;
    const outs = c.toJSON().outputs || [];
    const src = c.sharedModel.getSource();
    cells.push({{count: c.executionCount, src: src.slice(0, 80), heat: src.includes('score_heatmap'),
                 errors: outs.filter(o => o.output_type === 'error').map(o => o.ename + ': ' + o.evalue),
                 images: outs.filter(o => o.data && o.data['image/png']).length}});
  }}
  const k = nb.sessionContext.session && nb.sessionContext.session.kernel;
  return {{cells, kernel: k ? k.name : null, status: nb.sessionContext.kernelDisplayStatus}};
}}"""


def _open_and_run(page, lab, name: str) -> dict:
    page.goto(f"{lab['base']}/lab/tree/notebooks/{name}?token={lab['token']}&reset")
    page.wait_for_function(f"() => window.jupyterapp && {_NB} && {_NB}.context && "
                           f"{_NB}.context.path.endsWith('{name}') && {_NB}.sessionContext.session && "
                           f"{_NB}.sessionContext.session.kernel && {_NB}.sessionContext.kernelDisplayStatus === 'idle'",
                           timeout=120_000)
    page.evaluate("() => window.jupyterapp.commands.execute('notebook:run-all-cells')")
    page.wait_for_function(f"""() => {{
        const s = ({_STATE})();
        return s.status === 'idle' && s.cells.every(c => c.count !== null && c.count !== undefined)
               || s.cells.some(c => c.errors.length);
    }}""", timeout=CELL_TIMEOUT_MS, polling=1000)
    state = page.evaluate(_STATE)
    errors = [(c["src"], c["errors"]) for c in state["cells"] if c["errors"]]
    assert not errors, f"{name}: cells raised in the lab: {errors}; server log {lab['log']}"
    return state


def test_lab_serves_project_kernel_by_default(lab):
    assert lab["specs"]["default"] == "bnsae"
    assert "bnsae" in lab["specs"]["kernelspecs"]


def test_notebook04_explorer_in_browser(page, lab, shots):
    state = _open_and_run(page, lab, "04_bn_mask.ipynb")
    assert state["kernel"] == "bnsae"
    assert sum(c["images"] for c in state["cells"]) >= 1, "no figure among the outputs"
    assert page.locator(".jp-OutputArea-output img").count() >= 1, "no figure shown"

    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    explorer = page.locator(".widget-interact").first
    try:
        explorer.wait_for(state="visible", timeout=60_000)
    except PlaywrightTimeout:
        page.screenshot(path=str(shots / "04_no_explorer.png"))
        pytest.fail("the mask-threshold explorer did not render in the lab (widgets front end missing or "
                    f"mismatched?); screenshot {shots / '04_no_explorer.png'}")
    slider = explorer.locator(".widget-hslider")
    chooser = explorer.get_by_label("test case")                # beside it: the reading chooser
    reading = explorer.get_by_label("reading")
    assert slider.is_visible(), "the tau slider did not render (widgets front end missing?)"
    assert chooser.is_visible(), "the case chooser did not render"
    assert reading.is_visible(), "the reading chooser did not render"
    explorer.scroll_into_view_if_needed()
    readout = slider.locator(".widget-readout")
    printed = explorer.locator(".jp-OutputArea-output pre")
    images = explorer.locator(".jp-OutputArea-output img")
    images.first.wait_for(state="visible")
    before = {"readout": readout.inner_text().strip(), "printed": printed.last.inner_text(),
              "images": [images.nth(i).get_attribute("src") for i in range(images.count())]}
    explorer.screenshot(path=str(shots / "04_explorer_before_drag.png"))

    handle = slider.locator(".noUi-handle")
    track = slider.locator(".noUi-target")
    slider.scroll_into_view_if_needed()
    hb, tb = handle.bounding_box(), track.bounding_box()
    page.mouse.move(hb["x"] + hb["width"] / 2, hb["y"] + hb["height"] / 2)
    page.mouse.down()
    page.mouse.move(tb["x"] + 0.6 * tb["width"], tb["y"] + tb["height"] / 2, steps=12)
    page.mouse.up()
    page.wait_for_function(
        """([el, old]) => el.innerText.trim() !== old""",
        arg=[readout.element_handle(), before["readout"]], timeout=30_000)
    page.wait_for_function(
        """([el, old]) => { const p = el.querySelectorAll('.jp-OutputArea-output pre');
                            return p.length && p[p.length - 1].innerText !== old; }""",
        arg=[explorer.element_handle(), before["printed"]], timeout=60_000)
    images.first.wait_for(state="visible")
    page.wait_for_timeout(500)
    after = {"readout": readout.inner_text().strip(), "printed": printed.last.inner_text(),
             "images": [images.nth(i).get_attribute("src") for i in range(images.count())]}
    explorer.screenshot(path=str(shots / "04_explorer_after_drag.png"))

    options = chooser.locator("option").all_inner_texts()
    other = next(o for o in options if o != chooser.input_value())
    chooser.select_option(label=other)
    page.wait_for_function(
        """([el, old]) => { const i = el.querySelector('.jp-OutputArea-output img');
                            return i && i.getAttribute('src') !== old; }""",
        arg=[explorer.element_handle(), after["images"][0]], timeout=60_000)
    page.screenshot(path=str(shots / "04_page.png"))

    assert float(after["readout"]) > float(before["readout"]), (before["readout"], after["readout"])
    assert f"tau = {float(after['readout']):.2f}" in after["printed"], after["printed"]
    assert after["images"] and after["images"] != before["images"], "the panels were not redrawn"
    (shots / "04_readouts.json").write_text(json.dumps(
        {k: {"readout": v["readout"], "printed": v["printed"], "images": len(v["images"])}
         for k, v in (("before", before), ("after", after))}, indent=1))


def test_notebook09_heatmap_in_browser(page, lab, shots):
    state = _open_and_run(page, lab, "09_detection.ipynb")
    heat = [c for c in state["cells"] if c["heat"]]
    assert heat and heat[0]["images"] >= 1, "the search cell drew no heat map"
    cell = page.locator(".jp-CodeCell", has_text="score_heatmap").first
    img = cell.locator(".jp-OutputArea-output img").first
    img.scroll_into_view_if_needed()
    img.wait_for(state="visible")
    box = img.bounding_box()
    assert box["width"] > 200 and box["height"] > 50, box
    cell.screenshot(path=str(shots / "09_heatmap.png"))
