"""The Kinect v1-like camera: image size, pinhole intrinsics, the projector baseline, and the
camera pose above the table; plus the small numeric helpers every module shares."""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

H, W = 480, 640                      # Cornell's 640 x 480 images
FOCAL = 525.0                        # Kinect v1 focal length (px)
CX, CY = 319.5, 239.5                # principal point: the image centre
FB = 525.0 * 0.075                   # focal (px) x projector baseline 7.5 cm: disparity = FB / z px


@dataclass(frozen=True)
class Camera:
    height: float                # above the table top (m)
    pitch: float                 # downward tilt of the optical axis (rad)
    yaw: float

    @functools.cached_property
    def rotation(self) -> np.ndarray:
        """Columns: camera x (right), y (down), z (forward) in world (X right, Y forward, Z up)."""
        t, y = self.pitch, self.yaw
        xc = np.array([math.cos(y), math.sin(y), 0.0])
        fwd_flat = np.array([-math.sin(y), math.cos(y), 0.0])
        zc = math.cos(t) * fwd_flat + np.array([0, 0, -math.sin(t)])
        yc = np.cross(zc, xc)
        return np.stack([xc, yc, zc], axis=1)

    @property
    def origin(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.height])

    def project(self, pts: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> pixel (u, v) (..., 2)."""
        c = (np.asarray(pts) - self.origin) @ self.rotation       # camera coords
        return np.stack([FOCAL * c[..., 0] / c[..., 2] + CX, FOCAL * c[..., 1] / c[..., 2] + CY], axis=-1)


def camera_dirs() -> np.ndarray:
    """Per-pixel camera-frame ray directions with z = 1, (H, W, 3)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    return np.stack([(u - CX) / FOCAL, (v - CY) / FOCAL, np.ones_like(u)], axis=-1)


def smooth_noise(rng, shape_small, shape=(H, W)) -> np.ndarray:
    """A smooth random field: standard normals on a coarse grid, bicubically upsampled."""
    g = rng.standard_normal(shape_small).astype(np.float32)
    return cv2.resize(g, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def spread(u: float, lo: float, hi: float, law: str) -> float:
    """A value in ``[lo, hi]`` from one uniform draw ``u`` in [0, 1): ``"uniform"``, or ``"triangular"``
    (symmetric, peaked at the middle: the inverse of its distribution function)."""
    if law == "uniform":
        return lo + (hi - lo) * u
    if law == "triangular":
        t = math.sqrt(u / 2.0) if u < 0.5 else 1.0 - math.sqrt((1.0 - u) / 2.0)
        return lo + (hi - lo) * t
    raise ValueError(f"PoseConfig.law {law!r}: expected 'uniform' or 'triangular'")
