"""The sensors: the Kinect's colour camera (optics, Bayer mosaic, noise) and its depth sensor
(correlation window, axial noise, disparity steps, the projector's shadow and other holes).

The depth model: the true depth as the 9 px correlation window resolves it (a grey closing),
axial noise sigma(z) of Nguyen, Izadi and Lovell (3DIMPVT 2012), disparity quantised with
f b = 525 px x 7.5 cm, millimetre output; holes where the projector (7.5 cm right of the camera)
casts a shadow, at depth discontinuities, on dark surfaces and in IR-dropout blotches
(docs/twin.md, "Sensor and noise").
"""
from __future__ import annotations

import functools

import cv2
import numpy as np

from .config import CameraConfig, DepthConfig
from .geometry import FB

# OpenCV's code for an RGGB mosaic (R at (0, 0), B at (1, 1)) to RGB: it names the pattern by its
# second row's 2nd and 3rd pixels
_RGGB_TO_RGB = cv2.COLOR_BayerBG2RGB


@functools.lru_cache(maxsize=4)
def noise_bank(seed: int) -> np.ndarray:
    """4M standard normals (float32) per seed; images read windows at random offsets.

    Cheaper than drawing 1.2M fresh normals per image, and just as deterministic.
    """
    return np.random.default_rng([seed, 9_000_000]).standard_normal(1 << 22, dtype=np.float32)


def normals(seed: int, rng, shape) -> np.ndarray:
    """Standard normals of ``shape``: a window of the seed's bank at an offset drawn from ``rng``."""
    bank = noise_bank(seed)
    n = int(np.prod(shape))
    off = int(rng.integers(0, bank.size - n))
    return bank[off:off + n].reshape(shape)


def colour_camera(rgb: np.ndarray, noise: np.ndarray, cfg: CameraConfig = CameraConfig()) -> np.ndarray:
    """A float RGB render (H, W, 3) and standard normals of the same shape -> the camera's 8-bit RGB.

    Optics blur, then (``cfg.bayer``) the RGGB mosaic: one colour a pixel, the noise added to that
    raw image, the colours interpolated back bilinearly (OpenCV's demosaicing), which puts false
    colour at luminance edges; without the mosaic, white RGB noise. The same noise either way.
    """
    rgb = cv2.GaussianBlur(rgb, (3, 3), cfg.blur) if cfg.blur > 0 else rgb
    if not cfg.bayer:
        return np.clip(np.rint(rgb + noise * np.float32(cfg.noise)), 0, 255).astype(np.uint8)
    raw = np.empty(rgb.shape[:2], np.float32)
    for (i, j), ch in (((0, 0), 0), ((0, 1), 1), ((1, 0), 1), ((1, 1), 2)):
        raw[i::2, j::2] = rgb[i::2, j::2, ch] + noise[i::2, j::2, ch] * np.float32(cfg.noise)
    raw8 = np.clip(np.rint(raw), 0, 255).astype(np.uint8)
    return cv2.cvtColor(raw8, _RGGB_TO_RGB)


def projector_shadow(t: np.ndarray) -> np.ndarray:
    """Pixels the Kinect's projector (7.5 cm right of the camera) cannot see.

    A pixel at column u, depth z is lit by projector column g(u) = u - FB / z; it is
    in shadow when a pixel further right maps to a projector column left of it.
    """
    g = np.arange(t.shape[-1])[None, :] - FB / t
    cmin = np.minimum.accumulate(g[:, ::-1], axis=1)[:, ::-1]
    nxt = np.concatenate([cmin[:, 1:], np.full((t.shape[0], 1), np.inf)], axis=1)
    return g > nxt + 0.25


def discontinuities(t: np.ndarray, jump: float = 0.02) -> np.ndarray:
    """Pixels beside a depth jump of over ``jump`` m to a 4-neighbour."""
    d = np.zeros(t.shape, dtype=bool)
    dh = np.abs(np.diff(t, axis=1)) > jump
    dv = np.abs(np.diff(t, axis=0)) > jump
    d[:, 1:] |= dh
    d[:, :-1] |= dh
    d[1:, :] |= dv
    d[:-1, :] |= dv
    return d


def window_depth(t: np.ndarray, k: int) -> np.ndarray:
    """The depth a ``k``-px correlation window sees: a grey closing of the true depth ``t`` (metres)
    with a ``k``-px disc. A raised structure narrower than ``k`` px (a marker lying on the table, a
    frame of sunglasses) takes the depth of what surrounds it; a wider one keeps its depth and its
    edges where they are (the real sample's markers, 10 px wide, read 2.6-3.2 mm above the table,
    none of their pixels 8 mm)."""
    if k < 2:
        return t
    t = np.asarray(t)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (int(k), int(k)))
    return cv2.morphologyEx(t.astype(np.float32), cv2.MORPH_CLOSE, disc).astype(t.dtype)


def kinect_depth(t_true: np.ndarray, noise: np.ndarray, smooth: np.ndarray | None = None,
                 cfg: DepthConfig = DepthConfig()) -> np.ndarray:
    """Noisy, disparity-quantised camera depth in millimetres (float64).

    ``noise``: standard normals of the image's shape; ``smooth``: a spatially smooth
    field of unit standard deviation (None: none). sigma(z) is Nguyen et al.'s model.
    """
    sigma = cfg.sigma_base + cfg.sigma_quad * (t_true - cfg.sigma_z0) ** 2
    z = t_true + sigma * cfg.white * noise
    if smooth is not None:
        z = z + sigma * cfg.smooth * smooth
    q = cfg.subpixel
    disp = np.round(FB / z * q) / q
    return np.round(FB / disp * 1000.0, 2)


def inpaint_rows(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid pixels by linear interpolation along the row-major pixel order (as the public
    mirrors' tiffs are filled)."""
    flat = values.reshape(-1)
    v = valid.reshape(-1)
    if v.all():
        return values.copy()
    pos = np.flatnonzero(v)
    out = np.interp(np.arange(flat.size), pos, flat[pos])
    return out.reshape(values.shape)
