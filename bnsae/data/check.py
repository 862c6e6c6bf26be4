"""``data check``: open every file of a Cornell root and list each bad one.

Copies of Cornell (885 images, several GB, often from unofficial mirrors) arrive
with truncated or wrong files that the name-and-rectangle scan of
:func:`bnsae.data.cornell.load_dataset` cannot see. :func:`check_root` reads
each file the way the pipeline will (Lenz's step 1, loading an image's RGB,
depth and point cloud):

* ``pcdNNNNr.png`` and each background ``pcdbNNNNr.png``: decodes completely,
  640x480;
* ``pcdNNNNd.tiff``: decodes completely, one float channel of 640x480, finite
  and non-negative (0 = no data), not empty;
* ``pcdNNNN.txt``: a well-formed PCD header with the fields the reader needs
  and as many data rows as ``POINTS`` (:func:`bnsae.data.pointcloud.read_pcd`);
* ``cpos``/``cneg``: parse (already in the scan).

Files are checked in parallel (threads: decoding releases the GIL) with a
progress bar. Every bad file is listed, ``{"file", "problem"}``, in
``report.bad_files``; an image with a bad file is dropped from the returned
dataset and its rectangles are not counted as usable.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from tqdm.auto import tqdm

from .cornell import CornellDataset, CornellFormatError, _split_error, check_depth_values, load_dataset
from .pointcloud import PointCloudFormatError, read_pcd


def _check_png(path: Path) -> None:
    CornellDataset._read_png(path, decode_only=True)


def _check_tiff(path: Path) -> None:
    check_depth_values(CornellDataset._read_tiff(path), path)


def _check_pcd(path: Path) -> None:
    read_pcd(path)


_CHECKS = {"png": _check_png, "tiff": _check_tiff, "pcd": _check_pcd}


def check_file(kind: str, path) -> str | None:
    """The problem with one file (``kind``: png, tiff or pcd), or None if it is fine."""
    try:
        _CHECKS[kind](Path(path))
    except (CornellFormatError, PointCloudFormatError) as e:
        return _split_error(e)[1]
    except MemoryError:
        return "too large to decode"
    except Exception as e:          # anything else a damaged file provokes is still one bad file
        return f"unreadable ({type(e).__name__}: {e})"
    return None


def _tasks(ds: CornellDataset) -> list[tuple[int | None, str, Path]]:
    """``(image id or None, kind, path)`` for every file the check opens, largest first."""
    tasks = []
    for r in ds.records:
        tasks.append((r.image_id, "png", r.rgb_path))
        if r.depth_path is not None:
            tasks.append((r.image_id, "tiff", r.depth_path))
        if r.pcd_path is not None:
            tasks.append((r.image_id, "pcd", r.pcd_path))
    bgdir = ds.root / "backgrounds"
    backgrounds = set(bgdir.glob("pcdb*r.png")) if bgdir.is_dir() else set()
    backgrounds |= {r.background_path for r in ds.records if r.background_path is not None}
    tasks += [(None, "png", p) for p in sorted(backgrounds)]
    tasks.sort(key=lambda t: t[1] != "pcd")       # point clouds (slowest) start first
    return tasks


def check_root(root, quick: bool = False, workers: int | None = None, progress: bool = True) -> CornellDataset:
    """Scan ``root`` and open every file; returns the dataset of its usable images.

    ``quick``: only the scan (names and rectangle files). The report's
    ``bad_files`` lists every bad file (sorted by path), ``bad_images`` the
    images dropped for one; ``positive``, ``negative``, ``point_clouds``,
    ``no_depth`` and ``backgrounds`` count usable files only.
    """
    ds = load_dataset(root, strict=False)
    rep = ds.report
    if not quick:
        tasks = _tasks(ds)
        workers = workers or min(4, os.cpu_count() or 1)
        with ThreadPoolExecutor(max_workers=workers) as pool:
            results = list(tqdm(pool.map(lambda t: check_file(t[1], t[2]), tasks), total=len(tasks),
                                desc="data check", unit="file", disable=not progress))
        bad_ids = set()
        bad_backgrounds = set()
        for (iid, kind, path), problem in zip(tasks, results):
            if problem is None:
                continue
            rep.add_bad(path, problem)
            if iid is None:
                bad_backgrounds.add(path)
            else:
                bad_ids.add(iid)
        if bad_ids:
            keep = [r for r in ds.records if r.image_id not in bad_ids]
            rep.bad_images += len(bad_ids)
            rep.positive = sum(len(r.pos) for r in keep)
            rep.negative = sum(len(r.neg) for r in keep)
            rep.point_clouds = sum(r.pcd_path is not None for r in keep)
            rep.no_depth = sum(not r.has_depth for r in keep)
            rep.images_without_object = sum(r.object_id is None for r in keep)
            rep.objects = len({r.object_id for r in keep if r.object_id is not None})
            ds = CornellDataset(ds.root, keep, rep)
        rep.backgrounds -= sum(p.parent.name == "backgrounds" for p in bad_backgrounds)
    rep.bad_files.sort(key=lambda b: b["file"])
    return ds
