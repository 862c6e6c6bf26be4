"""One-command reproduction: execute the notebook suite, collect figures and tables, write REPORT.md.

``python -m bnsae reproduce [--data ROOT] [--profile paper|ci] [--out DIR]``
runs ``notebooks/NN_*.ipynb`` in order in a fresh kernel each (nbclient), with
``BNSAE_PROFILE``, ``BNSAE_DATA`` and ``BNSAE_OUT`` set for the kernels, so
that every notebook's :mod:`bnsae.artifacts` calls write PNG figures and
CSV/Markdown tables into ``DIR``. It then writes ``DIR/REPORT.md``: each of
the paper's Tables I-IV and Figs. 3, 5-9 with ours beside the paper's, a
verdict in words computed from the numbers, and the run's facts (data and its
load report, split and seeds, profile, versions and the lock's hash, device,
wall time per step and the machine's float32 matmul peak measured before the first notebook and
after each, :func:`matmul_peak_gflops`), ``DIR/REPORT.html`` (the same page, figures embedded) and an
HTML rendering beside each executed notebook (:mod:`bnsae.html`). While a
notebook runs, the progress bars its long cells print in the kernel (features,
training, cross-validation, detection) are shown in the terminal, and a cell
quiet for a minute says it is still running.

Everything expensive is cached (features, models, predictions), so a second
run with the same configuration re-executes the notebooks against the cache
in a fraction of the time, and an interrupted run resumes: caches and the
executed notebooks are written atomically.
"""
from __future__ import annotations

import asyncio
import hashlib
import json
import os
import platform
import re
import sys
import time
from importlib import metadata
from pathlib import Path

import nbformat
import numpy
import pandas as pd
import sklearn
import torch
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError
from tqdm.auto import tqdm

from . import __version__, artifacts, cache, config
from .data.cornell import load_dataset
from .data.default import default_root, describe_source
from .course import write_index
from .html import write_notebook_html, write_report_html
from .report import write_report
from .timing import PEAK_N, matmul_peak_gflops

NOTEBOOKS_DIR = Path(__file__).resolve().parents[1] / "notebooks"


class NotebookFailed(RuntimeError):
    """A notebook of the suite raised; the executed copy is kept for inspection."""


def notebook_paths(folder: Path | None = None) -> list[Path]:
    folder = folder or NOTEBOOKS_DIR
    paths = sorted(p for p in folder.glob("[0-9][0-9]_*.ipynb"))
    if not paths:
        raise FileNotFoundError(f"{folder}: no notebooks NN_*.ipynb found")
    return paths


# Run in each kernel before its first cell (``bnsae reproduce`` only; the lab and nbmake keep
# widget bars): tqdm.auto's bars become plain text bars on stderr, which :class:`_Progress`
# can show in the terminal, where the widget bars nbclient records would be invisible.
# A postfix update (training's loss) then waits for the bar's next timed refresh instead of
# printing a line per step.
KERNEL_SETUP = ("import functools, tqdm.auto as _a, tqdm.std as _s\n"
                "_a.tqdm, _a.trange = _s.tqdm, _s.trange\n"
                "_s.tqdm.set_postfix = functools.partialmethod(_s.tqdm.set_postfix, refresh=False)\n"
                "del _a, _s")
SILENCE_NOTE_S = 60.0        # a cell quiet for this long gets a "still running" line


class _Progress:
    """Terminal progress for one notebook: a cell-count bar whose postfix shows the kernel's
    live progress text; finished stderr lines (a closed tqdm bar, a warning) are printed above it,
    and a cell that prints nothing for :data:`SILENCE_NOTE_S` seconds gets a "still running" line."""

    def __init__(self, name: str, n_code: int):
        self._tqdm = tqdm
        self.name, self.bar, self.buf = name, tqdm(total=n_code, desc=f"  {name}", unit="cell", leave=False), ""
        self.cell, self.cell_t0, self.last = 0, time.monotonic(), time.monotonic()

    def start_cell(self, index: int) -> None:
        self.cell, self.cell_t0, self.last = index, time.monotonic(), time.monotonic()

    def stream(self, text: str) -> None:
        self.last = time.monotonic()
        *done, self.buf = (self.buf + text).split("\n")
        for line in done:
            seg = line.split("\r")[-1].strip()
            if seg:
                self._tqdm.write(f"    {seg}", file=sys.stderr)
        live = self.buf.split("\r")[-1].strip()
        self.bar.set_postfix_str(live[:100], refresh=True)

    def tick(self) -> None:
        now = time.monotonic()
        if now - self.last >= SILENCE_NOTE_S:
            self._tqdm.write(f"    {self.name}: cell {self.cell} still running "
                             f"({now - self.cell_t0:.0f} s so far)", file=sys.stderr)
            self.last = now

    def done_cell(self) -> None:
        self.bar.set_postfix_str("", refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def _client(nb, timeout: int, path: Path, progress: bool):
    """An nbclient ``NotebookClient``; with ``progress``, one that forwards the kernel's stderr."""

    class ForwardingClient(NotebookClient):
        def output(self, outs, msg, display_id, cell_index):
            if self.progress is not None and msg["msg_type"] == "stream" and msg["content"].get("name") == "stderr":
                self.progress.stream(msg["content"].get("text", ""))
            return super().output(outs, msg, display_id, cell_index)

    client = ForwardingClient(nb, timeout=timeout, kernel_name="python3",
                              resources={"metadata": {"path": str(path.parent)}})
    client.progress = None
    if not progress:
        return client
    client.progress = prog = _Progress(path.stem, sum(c.cell_type == "code" for c in nb.cells))
    orig = client.async_execute_cell
    state = {"setup": False}

    async def watched(cell, cell_index, *a, **k):
        if not state["setup"]:
            state["setup"] = True
            reply = await client.async_wait_for_reply(client.kc.execute(KERNEL_SETUP, silent=True, store_history=False))
            if reply is None or reply["content"].get("status") != "ok":
                raise RuntimeError(f"{path.name}: the kernel refused the progress set-up: {reply}")
        if cell.cell_type != "code":
            return await orig(cell, cell_index, *a, **k)
        prog.start_cell(cell_index)

        async def heartbeat():
            while True:
                await asyncio.sleep(5)
                prog.tick()
        beat = asyncio.ensure_future(heartbeat())
        try:
            return await orig(cell, cell_index, *a, **k)
        finally:
            beat.cancel()
            prog.done_cell()
    client.async_execute_cell = watched
    return client


def _execute(path: Path, out_path: Path, env: dict, timeout: int, progress: bool) -> float:
    nb = nbformat.read(path, as_version=4)
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    t0 = time.perf_counter()
    try:
        client = _client(nb, timeout, path, progress)
        log = open(out_path.with_suffix(".kernel.log"), "w")   # the kernel's own log lines stay off the console
        try:
            client.execute(stdout=log, stderr=log)
        except BaseException:
            # On SIGINT/SIGTERM nbclient's own handler shuts the kernel down and the run
            # then fails with a dead kernel or a cleanup error: report the interruption.
            if getattr(client, "_async_cleanup_kernel_future", None) is not None:
                raise KeyboardInterrupt from None
            raise
        finally:
            log.close()
            if client.progress is not None:
                client.progress.close()
            with cache.atomic_path(out_path) as tmp:
                nbformat.write(nb, tmp)
            write_notebook_html(nb, out_path.with_suffix(".html"))
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return time.perf_counter() - t0


def reproduce(data=None, profile: str | None = None, out=None, progress: bool = True,
              notebooks: list[Path] | None = None, timeout: int = 3600) -> Path:
    """Run the suite and write the report; returns the output folder."""
    t_start = time.perf_counter()
    peaks = [matmul_peak_gflops()]
    prof = config.profile(profile)
    if data is not None:
        root = Path(data).expanduser().resolve()
        if not root.is_dir():
            raise FileNotFoundError(f"{root}: no such dataset folder")
    else:
        root = default_root(prof)            # generates the synthetic twin if needed
    ds = load_dataset(root)
    out = Path(out) if out else config.home() / "results" / f"{prof.name}-{root.name}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "notebooks").mkdir(exist_ok=True)
    env = {config.PROFILE_ENV: prof.name, config.DATA_ENV: str(root.resolve()), artifacts.OUT_ENV: str(out.resolve()),
           config.HOME_ENV: str(config.home()),        # absolute: each kernel starts in its notebook's folder
           "MPLBACKEND": "Agg", "TQDM_MININTERVAL": "1"}   # text bars in the kernel: one update a second
    steps = []
    paths = notebooks or notebook_paths()
    if progress:
        print(f"bnsae reproduce: profile {prof.name}, {describe_source(root)}, {len(paths)} notebooks -> {out}",
              flush=True)
    for k, p in enumerate(paths, 1):
        if progress:
            print(f"[{k}/{len(paths)}] {p.stem} ...", flush=True)
        try:
            secs = _execute(p, out / "notebooks" / p.name, env, timeout, progress)
        except Exception as e:
            if not isinstance(e, CellExecutionError):
                raise
            raise NotebookFailed(f"{p.name} failed ({getattr(e, 'ename', '')}: {getattr(e, 'evalue', e)}); "
                                 f"executed copy: {out / 'notebooks' / p.name}") from e
        peaks.append(matmul_peak_gflops())
        steps.append({"step": p.stem, "seconds": round(secs, 1), "peak_gflops": round((peaks[-2] + peaks[-1]) / 2, 1)})
        if progress:
            print(f"[{k}/{len(paths)}] {p.stem} done in {secs:.1f} s (matmul peak {peaks[-2]:.0f} before, "
                  f"{peaks[-1]:.0f} GFLOP/s after)", flush=True)
    peak = {"start": round(peaks[0], 1), "end": round(peaks[-1], 1), "n": PEAK_N, "dtype": "float32"}
    facts = run_facts(prof, root, ds, steps, time.perf_counter() - t_start, peak)
    cache.atomic_write_text(out / "facts" / "run.json", json.dumps(facts, indent=1, default=str))
    write_report(out, facts)
    write_report_html(out)
    write_index(out)
    return out


LOCK_FILE = Path(__file__).resolve().parents[1] / "requirements.lock"


def lock_facts(lock: Path = LOCK_FILE) -> dict:
    """The lock's sha256 and whether the running environment matches it, package by package."""
    if not lock.is_file():
        return {"file": lock.name, "sha256": None, "note": f"{lock}: not found (not a checkout?)"}
    text = lock.read_text()
    pins = dict(re.findall(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s\\;]+)", text, re.M))
    differ = []
    for name, want in sorted(pins.items()):
        try:
            got = metadata.version(name)
        except metadata.PackageNotFoundError:
            got = "missing"
        if got != want:
            differ.append(f"{name} {got} (lock {want})")
    return {"file": lock.name, "sha256": hashlib.sha256(text.encode()).hexdigest(), "packages": len(pins),
            "differ": differ}


def run_facts(prof: config.Profile, root: Path, ds, steps: list, wall: float, peak: dict | None = None) -> dict:
    try:
        import open3d
        o3d = open3d.__version__
    except Exception as e:          # reported, not fatal: only the FPFH/Open3D-normal paths need it
        o3d = f"unavailable ({e})"
    dev = config.device()
    return {
        "bnsae": __version__, "profile": prof.name, "data": describe_source(root),
        "load_report": ds.report.as_dict(), "seeds": list(prof.experiment.seeds),
        "split": f"random rectangle split, {prof.experiment.test_fraction:.0%} test, stratified by label; "
                 f"detection: {prof.experiment.folds}-fold image-wise cross-validation",
        "versions": {"python": platform.python_version(), "torch": torch.__version__, "numpy": numpy.__version__,
                     "pandas": pd.__version__, "scikit-learn": sklearn.__version__, "open3d": o3d},
        "lock": lock_facts(),
        "device": str(dev) + ("" if dev.type == "cpu" else f" ({torch.cuda.get_device_name(dev)})"),
        "cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
        "steps": steps, "wall_seconds": round(wall, 1), "matmul_peak_gflops": peak, "argv": sys.argv,
    }
