"""One-command reproduction: execute the notebook suite, collect figures and tables, write REPORT.md.

``python -m bnsae reproduce [--data ROOT] [--profile paper|ci] [--out DIR]``
runs ``notebooks/NN_*.ipynb`` in order in a fresh kernel each (nbclient), with
``BNSAE_PROFILE``, ``BNSAE_DATA`` and ``BNSAE_OUT`` set for the kernels, so
that every notebook's :mod:`bnsae.artifacts` calls write PNG figures and
CSV/Markdown tables into ``DIR``. It then writes ``DIR/REPORT.md``: each of
the paper's Tables I-IV and Figs. 3, 5-9 with ours beside the paper's, a
verdict in words computed from the numbers, and the run's facts (data and its
load report, split and seeds, profile, versions, device, wall time per step).

Everything expensive is cached (features, models, predictions), so a second
run with the same configuration re-executes the notebooks against the cache
in a fraction of the time, and an interrupted run resumes: caches and the
executed notebooks are written atomically.
"""
from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import pandas as pd

from . import __version__, cache, config

NOTEBOOKS_DIR = Path(__file__).resolve().parents[1] / "notebooks"


class NotebookFailed(RuntimeError):
    """A notebook of the suite raised; the executed copy is kept for inspection."""


def notebook_paths(folder: Path | None = None) -> list[Path]:
    folder = folder or NOTEBOOKS_DIR
    paths = sorted(p for p in folder.glob("[0-9][0-9]_*.ipynb"))
    if not paths:
        raise FileNotFoundError(f"{folder}: no notebooks NN_*.ipynb found")
    return paths


def _execute(path: Path, out_path: Path, env: dict, timeout: int, progress: bool) -> float:
    import nbformat
    from nbclient import NotebookClient
    nb = nbformat.read(path, as_version=4)
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    t0 = time.perf_counter()
    try:
        client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                                resources={"metadata": {"path": str(path.parent)}})
        if progress:
            from tqdm.auto import tqdm
            n_code = sum(c.cell_type == "code" for c in nb.cells)
            bar = tqdm(total=n_code, desc=f"  {path.stem}", unit="cell", leave=False)
            orig = client.async_execute_cell

            async def counted(cell, *a, **k):
                r = await orig(cell, *a, **k)
                if cell.cell_type == "code":
                    bar.update(1)
                return r
            client.async_execute_cell = counted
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
            if progress:
                bar.close()
            with cache.atomic_path(out_path) as tmp:
                nbformat.write(nb, tmp)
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
    prof = config.profile(profile)
    from .data.cornell import load_dataset
    from .data.default import default_root, describe_source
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
    env = {config.PROFILE_ENV: prof.name, config.DATA_ENV: str(root), "BNSAE_OUT": str(out.resolve()),
           "MPLBACKEND": "Agg"}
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
            from nbclient.exceptions import CellExecutionError
            if not isinstance(e, CellExecutionError):
                raise
            raise NotebookFailed(f"{p.name} failed ({getattr(e, 'ename', '')}: {getattr(e, 'evalue', e)}); "
                                 f"executed copy: {out / 'notebooks' / p.name}") from e
        steps.append({"step": p.stem, "seconds": round(secs, 1)})
        if progress:
            print(f"[{k}/{len(paths)}] {p.stem} done in {secs:.1f} s", flush=True)
    facts = run_facts(prof, root, ds, steps, time.perf_counter() - t_start)
    cache.atomic_write_text(out / "facts" / "run.json", json.dumps(facts, indent=1, default=str))
    from .report import write_report
    write_report(out, facts)
    return out


def run_facts(prof: config.Profile, root: Path, ds, steps: list, wall: float) -> dict:
    import numpy
    import sklearn
    import torch
    try:
        import open3d
        o3d = open3d.__version__
    except Exception as e:          # reported, not fatal: only the FPFH/Open3D-normal paths need it
        o3d = f"unavailable ({e})"
    from .data.default import describe_source
    dev = config.device()
    return {
        "bnsae": __version__, "profile": prof.name, "data": describe_source(root),
        "load_report": ds.report.as_dict(), "seeds": list(prof.experiment.seeds),
        "split": f"random rectangle split, {prof.experiment.test_fraction:.0%} test, stratified by label; "
                 f"detection: {prof.experiment.folds}-fold image-wise cross-validation",
        "versions": {"python": platform.python_version(), "torch": torch.__version__, "numpy": numpy.__version__,
                     "pandas": pd.__version__, "scikit-learn": sklearn.__version__, "open3d": o3d},
        "device": str(dev) + ("" if dev.type == "cpu" else f" ({torch.cuda.get_device_name(dev)})"),
        "cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
        "steps": steps, "wall_seconds": round(wall, 1), "argv": sys.argv,
    }
