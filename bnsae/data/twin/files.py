"""Cornell's files: ``pcdNNNNr.png`` (640x480 RGB), ``pcdNNNNd.tiff`` (float32 range in metres,
holes inpainted, as the public mirrors ship), ``pcdNNNNcpos.txt`` / ``cneg.txt`` (four ``x y``
lines a rectangle, trailing spaces as in the originals), the ASCII point cloud ``pcdNNNN.txt``
(mm, camera frame, measured pixels only) and ``backgrounds/pcdbNNNNr.png``; the quirks (empty
``cneg`` files, CRLF line endings, NaN vertices) where the plan puts them.

PNGs are written by OpenCV (zlib level 1, Huffman-only), about twice as fast as Pillow here at
~420 kB a file, close to the originals' size.
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import tifffile

from ..pointcloud import format_pcd
from .config import TwinConfig
from .plan import ImagePlan, image_folder
from .rects import rect_from_params
from .render import render_image
from .scene import background_scene
from .sensor import colour_camera, normals

_TWIN = TwinConfig()


def _fmt_num(v: float) -> str:
    s = f"{v:.3f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def format_rectangles(rects: np.ndarray, crlf: bool = False) -> str:
    """Cornell's cpos/cneg text: 4 lines ``x y`` per rectangle, a trailing space on
    the first three (as the original files), NaN written as ``NaN``."""
    lines = []
    for r in rects:
        for k in range(4):
            x, y = r[k]
            xs = "NaN" if math.isnan(x) else _fmt_num(x)
            ys = "NaN" if math.isnan(y) else _fmt_num(y)
            lines.append(f"{xs} {ys}" + (" " if k < 3 else ""))
    if not lines:
        return ""
    nl = "\r\n" if crlf else "\n"
    return nl.join(lines) + nl


def write_bytes(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)


def png_bytes(rgb: np.ndarray) -> bytes:
    """8-bit RGB PNG; OpenCV's encoder with Huffman-only zlib is about 2x faster than
    Pillow's at a similar size (~420 kB, as the real files)."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]),
                           [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _write_tiff(path: Path, depth: np.ndarray) -> None:
    tifffile.imwrite(path, depth.astype(np.float32), photometric="minisblack", metadata=None)


def write_background(out: Path, seed: int, bg: int, config: TwinConfig = _TWIN) -> None:
    """``backgrounds/pcdbNNNNr.png``: the empty scene through the colour camera."""
    scene = background_scene(seed, bg, config.scene)
    rng = np.random.default_rng([seed, 6_000_000 + bg])
    rgb = scene["rgb"] * rng.uniform(0.97, 1.03) * np.asarray(config.colour.white_balance, dtype=np.float32)
    rgb8 = colour_camera(rgb, normals(seed, rng, rgb.shape), config.camera)
    write_bytes(out / "backgrounds" / f"pcdb{bg:04d}r.png", png_bytes(rgb8))


def write_image(out: Path, seed: int, plan: ImagePlan, config: TwinConfig = _TWIN) -> dict:
    """Render one image and write its files; return what z.txt and the manifest need."""
    res = render_image(seed, plan, config)
    folder = out / image_folder(plan.image_id)
    stem = f"pcd{plan.image_id:04d}"
    write_bytes(folder / f"{stem}r.png", png_bytes(res["rgb"]))
    _write_tiff(folder / f"{stem}d.tiff", res["depth"])
    pos, neg = res["pos"], res["neg"]
    nan_rects = 0
    if "nan_rect" in plan.quirks:                                    # an unusable, NaN-vertex rectangle
        bad = pos[:1].copy() if len(pos) else rect_from_params(320, 240, 0, 30, 20)[None]
        bad[0, 2:] = np.nan
        pos = np.concatenate([pos, bad])
        nan_rects = 1
    if "empty_cneg" in plan.quirks:
        neg = neg[:0]
    crlf = "crlf" in plan.quirks
    write_bytes(folder / f"{stem}cpos.txt", format_rectangles(pos, crlf).encode())
    write_bytes(folder / f"{stem}cneg.txt", format_rectangles(neg, crlf).encode())
    if plan.pointcloud:
        xyz, index = res["cloud"]
        write_bytes(folder / f"{stem}.txt", format_pcd(xyz, index, decimals=3).encode())
    return dict(image_id=plan.image_id, positive=int(len(pos) - nan_rects), negative=int(len(neg)),
                nan=nan_rects, z_lines=int(len(pos) + len(neg)))
