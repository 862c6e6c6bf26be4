"""From a Cornell image to the networks' input crop and target maps, and back.

Each image is prepared once (:func:`prepare_image`): RGB, depth in metres with its holes
(0 = no data) filled by ``cv2.inpaint`` (Navier-Stokes, radius 1 px, the fill the releases
apply to Cornell depth; the shared sample's depth comes already inpainted), its positive
rectangles, and the two crop centres of the protocols (:data:`CROPS`):

* ``"gt"``: the mean of the image's own ground-truth rectangle vertices, what GR-ConvNet's
  release does at training *and test* time (docs/modern.md): the crop is told where
  the object is. Reported only to compare with the published figures.
* ``"object"``: the centre of the object found by background subtraction, the region the
  BN-SAE search uses (:func:`bnsae.detection.object_mask`: its search region's centre; the
  image's centre when no object is found). No ground truth at test time: the headline.

A crop is one affine map image -> network input (:func:`crop_affine`): centred on ``c``
(kept far enough from the edges that an unrotated, unzoomed crop lies inside the image, as
the releases clip it), turned by ``rot``, covering ``crop * zoom`` image pixels, resampled to
``out_px`` pixels (``cv2.warpAffine``, bilinear, edges replicated). Rectangles go through the
same map (:func:`crop_sample`); detected grasps come back through its inverse
(:func:`rects_to_image`).

Network inputs (:func:`network_input`): depth minus the crop's mean, clipped to ±1 m;
RGB / 255 minus the crop's mean per channel. GR-ConvNet reads ``(D, R, G, B)``, GG-CNN ``D``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..detection import object_mask

CROPS = ("object", "gt")


def check_crop(crop: str) -> str:
    if crop not in CROPS:
        raise ValueError(f"unknown crop protocol {crop!r}; choose from {CROPS} "
                         "('object': background subtraction, the fair one; 'gt': centred on the ground truth)")
    return crop


@dataclass
class Prepared:
    """One image ready for cropping (module docstring)."""
    image_id: int
    rgb: np.ndarray                 # (H, W, 3) uint8
    depth: np.ndarray               # (H, W) float32 metres, holes filled
    pos: np.ndarray                 # (P, 4, 2) positive rectangles, image px
    centres: dict                   # crop protocol -> (cx, cy) image px
    centre_seconds: float = 0.0     # time spent finding the object's centre (the "object" crop's cost)


def fill_depth(depth: np.ndarray) -> np.ndarray:
    """Depth with its 0 (no data) pixels filled by ``cv2.inpaint`` (Navier-Stokes, radius 1)."""
    d = np.asarray(depth, dtype=np.float32)
    holes = d <= 0
    if not holes.any():
        return d
    if holes.all():
        raise ValueError("depth image has no valid pixel to fill its holes from")
    return cv2.inpaint(d, holes.astype(np.uint8), 1, cv2.INPAINT_NS)


def object_centre(rgb, background, depth, search_cfg) -> tuple[float, float]:
    """Centre of the object's search region by background subtraction (or depth above the
    table without a background), :func:`bnsae.detection.object_mask`."""
    mask, (x0, y0, x1, y1) = object_mask(rgb, background, depth, search_cfg)
    if not mask.any():
        h, w = rgb.shape[:2]
        return (w - 1) / 2, (h - 1) / 2
    return (x0 + x1 - 1) / 2, (y0 + y1 - 1) / 2


def prepare_image(ds, rec, search_cfg, depth_source: str = "range") -> Prepared:
    """Load and prepare one record of a :class:`~bnsae.data.cornell.CornellDataset`."""
    rgb = ds.load_rgb(rec)
    depth = ds.load_depth(rec, source=depth_source)
    if depth is None:
        raise ValueError(f"{rec.rgb_path}: no depth image (d.tiff or point cloud) for the modern detectors")
    pos = np.asarray(rec.pos, dtype=np.float64).reshape(-1, 4, 2)
    background = ds.load_background(rec)
    t = time.perf_counter()
    centres = {"object": object_centre(rgb, background, depth, search_cfg)}
    secs = time.perf_counter() - t
    if len(pos):
        m = pos.reshape(-1, 2).mean(0)
        centres["gt"] = (float(m[0]), float(m[1]))
    return Prepared(rec.image_id, rgb, fill_depth(depth), pos, centres, secs)


def crop_affine(centre, crop: int, out_px: int, shape, rot: float = 0.0, zoom: float = 1.0) -> np.ndarray:
    """The ``(2, 3)`` affine map image px -> network input px (module docstring): input =
    ``s R (p - c') + (out_px - 1) / 2`` with ``s = out_px / (crop * zoom)``, ``R`` a turn by
    ``rot`` and ``c'`` the centre clipped so that a ``crop`` px square around it fits ``shape``."""
    h, w = shape[:2]
    half = crop / 2
    cx = float(np.clip(centre[0], min(half, w / 2), max(w - half, w / 2)))
    cy = float(np.clip(centre[1], min(half, h / 2), max(h - half, h / 2)))
    s = out_px / (crop * zoom)
    c, sn = np.cos(rot), np.sin(rot)
    lin = s * np.array([[c, -sn], [sn, c]])
    off = (out_px - 1) / 2 - lin @ np.array([cx, cy])
    return np.concatenate([lin, off[:, None]], 1)


def apply_affine(M: np.ndarray, pts) -> np.ndarray:
    """Points ``(..., 2)`` through the affine map ``M (2, 3)``."""
    p = np.asarray(pts, dtype=np.float64)
    return p @ M[:, :2].T + M[:, 2]


def invert_affine(M: np.ndarray) -> np.ndarray:
    inv = np.linalg.inv(M[:, :2])
    return np.concatenate([inv, (-inv @ M[:, 2])[:, None]], 1)


def network_input(rgb_crop: np.ndarray | None, depth_crop: np.ndarray) -> np.ndarray:
    """``(C, S, S)`` float32: depth minus its mean clipped to ±1 m, then (with ``rgb_crop``)
    RGB / 255 minus its per-channel mean."""
    d = depth_crop.astype(np.float32)
    d = np.clip(d - d.mean(), -1.0, 1.0)[None]
    if rgb_crop is None:
        return d
    c = rgb_crop.astype(np.float32) / 255.0
    c = (c - c.reshape(-1, 3).mean(0)).transpose(2, 0, 1)
    return np.concatenate([d, c], 0)


def crop_sample(p: Prepared, M: np.ndarray, out_px: int, rgb: bool):
    """``(input (C, S, S) float32, positives (P, 4, 2) in input px)`` of image ``p`` under ``M``."""
    size = (out_px, out_px)
    dcrop = cv2.warpAffine(p.depth, M, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    ccrop = cv2.warpAffine(p.rgb, M, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) if rgb else None
    return network_input(ccrop, dcrop), apply_affine(M, p.pos)


def rects_to_image(M: np.ndarray, rects) -> np.ndarray:
    """Rectangles ``(K, 4, 2)`` in network input px back to image px (vertex order kept)."""
    return apply_affine(invert_affine(M), np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2))


def batch_tensor(arrays, device) -> torch.Tensor:
    return torch.from_numpy(np.stack(arrays)).to(device)

