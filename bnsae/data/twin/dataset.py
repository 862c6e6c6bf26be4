"""Writing a whole twin: the plan, the per-image work (in a process pool for larger sets), z.txt,
the ``SYNTH_COMPLETE.json`` marker, and the atomic rename; the cache check and the default-data hook.

The dataset is generated in ``.<name>.partial-XXXX`` beside ``out`` and renamed at the end;
the marker (the configuration and the counts) is written last. The same seed and config give
byte-identical files whatever the number of worker processes (``tests/test_twin_bytes.py``).
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import tempfile
from dataclasses import asdict
from pathlib import Path

import cv2
from tqdm.auto import tqdm

from ..cornell import PAPER_OBJECTS  # Table II/IV object -> the names standing for it
from . import files
from .config import TwinConfig
from .plan import background_ids, image_folder, make_plan, quirk_names

# The twin's cache identity, written into the marker: a cached twin whose marker holds another
# value is regenerated, so raise it whenever a change alters the files the twin writes (and
# update tests/twin_bytes.json with it).
TWIN_VERSION = 17
# the marker's "generator" field, part of the same identity
TWIN_NAME = "bnsae.data.synth"
MARKER = "SYNTH_COMPLETE.json"
_TWIN = TwinConfig()


def _init_worker():
    cv2.setNumThreads(1)


def _worker(args):
    kind, out, seed, item, config = args
    if kind == "bg":
        files.write_background(Path(out), seed, item, config)
        return None
    return files.write_image(Path(out), seed, item, config)


def _run(tasks: list, workers: int, progress: bool) -> list:
    """Every task's result, in order, in this process (``workers`` <= 1) or a spawned pool."""
    results = []
    bar = tqdm(total=len(tasks), desc="synthetic Cornell", unit="file set") if progress else None
    if workers <= 1:
        for t in tasks:
            results.append(_worker(t))
            if bar is not None:
                bar.update()
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker) as pool:
            # images of one background in one chunk keep the per-process scene cache warm
            for r in pool.imap(_worker, tasks, chunksize=4):
                results.append(r)
                if bar is not None:
                    bar.update()
    if bar is not None:
        bar.close()
    return results


def _manifest(plan, by_id: dict, images, seed, pointclouds, backgrounds, config: TwinConfig) -> dict:
    manifest = dict(
        generator=TWIN_NAME, generator_version=TWIN_VERSION,
        config=dict(images=images, seed=seed, pointclouds=pointclouds, backgrounds=backgrounds),
        counts=dict(images=len(plan), positive=sum(r["positive"] for r in by_id.values()),
                    negative=sum(r["negative"] for r in by_id.values()),
                    nan_rectangles=sum(r["nan"] for r in by_id.values()),
                    objects=len({p.object_id for p in plan}),
                    point_clouds=sum(p.pointcloud for p in plan), backgrounds=backgrounds),
        quirks={q: [p.image_id for p in plan if q in p.quirks] for q in quirk_names(config.quirks)},
        point_cloud_ids=[p.image_id for p in plan if p.pointcloud],
        objects={str(p.object_id): [p.family, p.object_name] for p in plan},
        paper_objects={k: list(v) for k, v in PAPER_OBJECTS.items()},
    )
    if config != _TWIN:                     # another twin than the default: its settings, in full
        manifest["twin_config"] = asdict(config)
    return manifest


def write_synthetic_dataset(out, images: int = 885, seed: int = 0, pointclouds: int = 40,
                            backgrounds: int = 11, progress: bool = True, config: TwinConfig = _TWIN,
                            workers: int | None = None, overwrite: bool = False) -> Path:
    """Write a complete Cornell-format synthetic dataset at ``out`` and return its path.

    Generated in ``out.parent/.<name>.partial-XXXX`` and renamed to ``out`` when
    complete (``SYNTH_COMPLETE.json`` written last, before the rename). ``out``
    must not exist unless ``overwrite`` (then it is replaced). ``workers``
    processes (default: 1 below 40 images, else up to 2) render images in
    parallel; the output does not depend on it. ``config``: every setting of the twin.
    """
    out = Path(out).expanduser().absolute()
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass overwrite=True to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    plan = make_plan(images, seed, pointclouds, backgrounds, config.shapes, config.quirks)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        for folder in sorted({image_folder(p.image_id) for p in plan}) + ["backgrounds"]:
            (tmp / folder).mkdir()
        tasks = [("bg", str(tmp), seed, b, config) for b in background_ids(backgrounds)]
        tasks += [("img", str(tmp), seed, p, config) for p in plan]
        if workers is None:                                         # a pool only pays off for larger sets
            workers = 1 if images < 40 else min(2, os.cpu_count() or 1)
        by_id = {r["image_id"]: r for r in _run(tasks, workers, progress) if r is not None}
        zl = [f"{p.image_id:04d} {p.object_id} {p.object_name} pcdb_{p.background:04d}\n" * by_id[p.image_id]["z_lines"]
              for p in plan]
        files.write_bytes(tmp / "z.txt", "".join(zl).encode())
        manifest = _manifest(plan, by_id, images, seed, pointclouds, backgrounds, config)
        files.write_bytes(tmp / MARKER, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, old / "x")
            shutil.rmtree(old, ignore_errors=True)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def is_complete(root, cfg=None) -> bool:
    """True when ``root`` holds a finished synthetic dataset (for ``cfg``, a
    :class:`~bnsae.config.SynthConfig`, if given: its sizes, this twin version, the default settings)."""
    marker = Path(root) / MARKER
    if not marker.is_file():
        return False
    if cfg is None:
        return True
    try:
        m = json.loads(marker.read_text())
    except (OSError, ValueError):
        return False
    want = dict(images=cfg.images, seed=cfg.seed, pointclouds=cfg.pointclouds, backgrounds=cfg.backgrounds)
    return m.get("config") == want and m.get("generator_version") == TWIN_VERSION and "twin_config" not in m


def ensure_synthetic(root, cfg, progress: bool = True) -> Path:
    """Generate the synthetic dataset for ``cfg`` (a :class:`~bnsae.config.SynthConfig`) at
    ``root`` unless it already holds it (its ``SYNTH_COMPLETE.json`` matches).

    A root holding another synthetic set (marker with a different config) is
    replaced; a non-empty folder without a marker is never touched (error).
    """
    root = Path(root).expanduser().absolute()
    if is_complete(root, cfg):
        return root
    overwrite = False
    if root.exists():
        if (root / MARKER).is_file():
            overwrite = True
        elif root.is_dir() and not any(root.iterdir()):
            root.rmdir()
        else:
            raise FileExistsError(f"{root} exists and is not a synthetic dataset (no {MARKER}); "
                                  f"refusing to overwrite it")
    try:
        return write_synthetic_dataset(root, images=cfg.images, seed=cfg.seed, pointclouds=cfg.pointclouds,
                                       backgrounds=cfg.backgrounds, progress=progress, overwrite=overwrite)
    except FileExistsError:
        if is_complete(root, cfg):                                   # another process finished first
            return root
        raise
