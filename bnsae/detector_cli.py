"""The grasp detector's commands: ``python -m bnsae train ...`` and ``python -m bnsae predict ...``.

:mod:`bnsae.cli` defines their options and calls :func:`cmd_train` / :func:`cmd_predict`, importing
this module only when one of them runs (so ``python -m bnsae --help`` loads no torch);
``python -m bnsae.detector_cli {train,predict} ...`` runs them through :func:`bnsae.cli.main`. Every bad input
(a missing or unreadable file, a depth of the wrong shape or unit, an all-zero or all-NaN depth,
a model file of another format version or a damaged one) raises a ``ValueError`` subclass naming
the file and the problem, which the command line prints as one line before exiting with status 2;
nothing is written to ``--out`` or ``--vis`` then: a model is saved only once trained, and every
input pair is read and checked before the first image is searched.

``--rgb`` and ``--depth`` take a file, a folder or a glob. Several images are paired by Cornell's
names where every name is one (``pcdNNNNr.png`` with ``pcdNNNNd.tiff``/``.png``/``.npy``, by the
number), else in sorted order (equal counts needed). A folder stands for its Cornell RGB (or
depth) files if it has any, else for all its files with an image (depth) suffix.

:func:`draw_grasps` draws an image's grasps (``predict --vis``, ``detect --vis``).
"""
from __future__ import annotations

import glob
import json
import re
import sys
import time
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from . import cli
from .cache import atomic_path
from .data.rgbd import DEPTH_SUFFIXES, RGB_SUFFIXES, read_frame, read_rgb
from .detector import Detector, ModelFileError, user_mode
from .figures import draw_rectangles

CORNELL_RGB = re.compile(r"^pcd(\d{4})r\.png$")
CORNELL_DEPTH = re.compile(r"^pcd(\d{4})d\.(tiff|tif|png|npy)$")


class InputError(ValueError):
    """A bad command-line input: one line, exit status 2."""


# --------------------------------------------------------------------------- inputs
def _expand(spec: str, suffixes, cornell: re.Pattern, what: str) -> list[Path]:
    """The files ``spec`` names (module docstring): a file, a folder or a glob, sorted."""
    p = Path(spec).expanduser()
    if any(c in spec for c in "*?["):
        files = sorted(Path(f) for f in glob.glob(str(p)) if Path(f).is_file())
        if not files:
            raise InputError(f"{spec}: no {what} file matches")
        return files
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.is_file())
        named = [f for f in files if cornell.match(f.name)]
        files = named or [f for f in files if f.suffix.lower() in suffixes]
        if not files:
            raise InputError(f"{p}: no {what} files in this folder")
        return files
    return [p]                                   # one file: the reader names it if it is missing


def pair_inputs(rgb: str, depth: str) -> list[tuple[Path, Path]]:
    """``(rgb file, depth file)`` pairs of ``--rgb`` and ``--depth`` (module docstring)."""
    rgbs = _expand(rgb, RGB_SUFFIXES, CORNELL_RGB, "RGB")
    depths = _expand(depth, DEPTH_SUFFIXES, CORNELL_DEPTH, "depth")
    if len(rgbs) == 1 and len(depths) == 1:
        return [(rgbs[0], depths[0])]
    both = sorted({f.resolve() for f in rgbs} & {f.resolve() for f in depths})
    if both:
        raise InputError(f"{both[0]}: given as both RGB and depth; pass --rgb and --depth as globs that "
                         f"tell them apart (e.g. '*_color.png' and '*_depth.png')")
    rid = {CORNELL_RGB.match(f.name).group(1): f for f in rgbs if CORNELL_RGB.match(f.name)}
    did = {CORNELL_DEPTH.match(f.name).group(1): f for f in depths if CORNELL_DEPTH.match(f.name)}
    if len(rid) == len(rgbs) and len(did) == len(depths):       # Cornell names: pair by the number
        if len(did) != len(depths) or set(rid) != set(did):
            lone = sorted(set(rid) ^ set(did))[0]
            side = "depth" if lone in rid else "RGB"
            raise InputError(f"{(rid.get(lone) or did.get(lone))}: no {side} file pcd{lone}... beside it")
        return [(rid[k], did[k]) for k in sorted(rid)]
    if len(rgbs) != len(depths):
        raise InputError(f"{rgb}: {len(rgbs)} RGB file(s) but {depth}: {len(depths)} depth file(s); "
                         f"they are paired in sorted order")
    return list(zip(rgbs, depths))


# --------------------------------------------------------------------------- drawing
def draw_grasps(path, rgb, grasps, title: str | None = None, gt=None) -> Path:
    """Write ``rgb`` (the file's own pixels) with ``grasps`` drawn to ``path`` (PNG, atomically):
    the top-1 thick in the ``top-1`` colour of :data:`bnsae.figures.COLORS`, the others thinner
    in the ``top-5`` colour, the closing edge ``p1->p2`` thicker (:func:`bnsae.figures.draw_rectangles`);
    ``gt`` (K, 4, 2), e.g. the image's labelled positives, thin in the ``pos`` colour beneath them."""
    H, W = rgb.shape[:2]
    fig = Figure(figsize=(W / 100, H / 100), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(rgb)
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.axis("off")
    lw = max(1.0, W / 640)
    if gt is not None and len(gt):
        draw_rectangles(ax, gt, "pos", lw=0.7 * lw, label=f"labelled positives ({len(gt)})")
    if len(grasps) > 1:
        draw_rectangles(ax, grasps.rects[1:], "top-5", lw=lw, label=f"grasps 2-{len(grasps)}")
    if len(grasps):
        draw_rectangles(ax, grasps.rects[:1], "top-1", lw=2 * lw,
                        label=f"top-1 (score {grasps.score[0]:.3f})")
    if len(grasps) or (gt is not None and len(gt)):
        ax.legend(loc="lower left", fontsize=8 * lw, framealpha=0.85)
    if title:
        ax.text(0.01, 0.99, title, transform=ax.transAxes, va="top", fontsize=8 * lw,
                bbox={"facecolor": "white", "alpha": 0.8, "linewidth": 0})
    path = Path(path)
    with atomic_path(path, clean_stale=True) as tmp:
        with open(tmp, "wb") as fh:
            fig.savefig(fh, format="png", dpi=100)
        user_mode(tmp)
    return path


# --------------------------------------------------------------------------- commands
def cmd_train(a) -> int:
    data = Path(a.data).expanduser()
    if not data.is_dir():
        raise InputError(f"{data}: {'is a file, not' if data.exists() else 'no such folder, expected'} a "
                         f"Cornell-format dataset folder")
    out = Path(a.out).expanduser()
    if out.is_dir():
        raise ModelFileError(f"{out}: is a folder, expected a model file name")
    t = time.perf_counter()
    held = [o for o in (a.exclude_objects or "").split(",") if o.strip()]
    det = Detector.train(data, method=a.method, prof=a.profile, seed=a.seed, progress=not a.quiet,
                         detector=a.detector, exclude_objects=held)
    det.save(out)
    td = det.training_data
    res = {"out": str(out), "bytes": out.stat().st_size, "method": det.method, "detector": det.detector,
           "profile": det.profile.name, "seed": det.seed, "images_trained": td["images_trained"],
           "rectangles": td["rectangles"],
           "held_back_images": td["held_back_images"], "training_rows": det.stats.get("n_train"),
           "content_sha256": td["content_sha256"], "seconds": round(time.perf_counter() - t, 2)}
    print(json.dumps(res) if a.json else "\n".join(f"{k}: {v}" for k, v in res.items()))
    return 0


def cmd_predict(a) -> int:
    if a.top < 1:
        raise InputError(f"--top {a.top}: must be at least 1")
    det = Detector.load(a.model)
    pairs = pair_inputs(a.rgb, a.depth)
    many = len(pairs) > 1 or (a.vis is not None and Path(a.vis).is_dir())
    if a.vis is not None and not many and Path(a.vis).suffix.lower() != ".png":
        raise InputError(f"{a.vis}: --vis for one image is a .png file name")
    frames = {}
    for rgb, depth in pairs:                 # every input checked before anything is searched or written
        f = read_frame(rgb, depth, a.depth_unit, a.background)
        if len(pairs) == 1:
            frames[rgb] = f
    for rgb, depth in pairs:
        f = frames.get(rgb) or read_frame(rgb, depth, a.depth_unit, a.background)
        g = det.predict_frame(f, top=a.top)
        vis = None
        if a.vis is not None:
            vis = Path(a.vis) / f"{rgb.stem}.grasps.png" if many else Path(a.vis)
            draw_grasps(vis, read_rgb(rgb), g, title=f"{rgb.name}: {det.method} ({det.detector}), "
                                                     f"top {len(g)} of {g.n_candidates}")
        res = {"rgb": str(rgb), "depth": str(depth), "size": list(f.size), "scale": f.scale,
               "depth_unit": f.unit, "n_candidates": g.n_candidates, "seconds": round(g.seconds, 4),
               "vis": None if vis is None else str(vis), "grasps": g.to_list()}
        if a.json:
            print(json.dumps(res))
        else:
            print(f"{rgb} ({f.size[0]}x{f.size[1]}, depth {f.unit}): {g.n_candidates} candidates, "
                  f"{g.seconds:.2f} s" + (f", drawn to {vis}" if vis else ""))
            if len(g):
                print(g.to_frame().round(3).to_string(index=False))
    return 0


def main(argv=None) -> int:
    """``python -m bnsae.detector_cli {train,predict} ...``: :func:`bnsae.cli.main`."""
    return cli.main(argv)


if __name__ == "__main__":
    sys.exit(main())
