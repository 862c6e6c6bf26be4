"""One RGB-D image from any camera, read into the search's frame (Lenz's step 0: the input).

The detector (:mod:`bnsae.detector`) searches a 640x480 RGB image with its depth in metres,
0 = no data, as :meth:`bnsae.data.cornell.CornellDataset.load_depth` gives it. This module reads
what cameras and their tools write and says in one line what is wrong with a file that does not
fit (:class:`RGBDError`, a ``ValueError``, naming the file and the problem).

* **RGB**: any image Pillow reads (PNG, JPEG, ...), converted to 8-bit RGB (alpha dropped).
* **Depth** (:func:`read_depth`): Cornell's float TIFF (``pcdNNNNd.tiff``, metres), a 16-bit
  PNG or TIFF in millimetres (what RealSense and Kinect tools save), or a ``.npy`` array.
  The unit is either given (``unit="m"`` or ``"mm"``) or detected by :data:`UNIT_RULE`:
  integer pixels are millimetres; float pixels are millimetres when the median of the valid
  (finite, non-zero) depths exceeds :data:`MM_MEDIAN_ABOVE` (20: no RGB-D camera sees 20 m,
  none focuses at 20 mm), else metres. Either way the median valid depth in metres must lie
  in :data:`PLAUSIBLE_M` (0.05 to 20 m), so that a wrong ``unit`` is refused, never scaled by
  a factor of 1000. NaN and inf pixels (how some tools mark "no data") become 0; an image
  without a single valid pixel, negative depths, more than one channel or an 8-bit depth
  image are refused.
* **Size** (:func:`to_search_frame`): images of another size with the same 4:3 aspect ratio
  (e.g. 1280x960, 320x240) are resized to 640x480, RGB and background bilinear, depth
  nearest-neighbour so that no depth is invented between an object and the table;
  :meth:`Frame.to_original` maps rectangles back to the file's pixel coordinates. Other
  aspect ratios (e.g. 16:9) are refused: a non-uniform resize would turn grasp rectangles into
  parallelograms, and a crop would choose the scene for the user.

Camera depth is usually *z* (distance along the optical axis); Cornell's TIFFs hold *range*
(distance from the camera centre). At a Kinect v1's field of view (57 x 43 degrees) range exceeds
z by up to 20 % in the image corners and not at all in the centre; the features subtract a fitted
table surface and whiten each rectangle's depth by its own mean and spread (docs/method.md s.3),
which takes out an offset and a scale within each rectangle but not the rest of that smooth
difference; how a model trained on Cornell's range fares on a camera's z is not measured here.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import tifffile
from PIL import Image, UnidentifiedImageError

from ..config import IMAGE_HEIGHT, IMAGE_WIDTH

DEPTH_UNITS = {"m": 1.0, "mm": 1e-3}
MM_MEDIAN_ABOVE = 20.0
PLAUSIBLE_M = (0.05, 20.0)
UNIT_RULE = (f"integer pixels are mm; float pixels are mm when their median valid value exceeds "
             f"{MM_MEDIAN_ABOVE:g}, else metres")
DEPTH_SUFFIXES = (".tiff", ".tif", ".png", ".npy")
RGB_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class RGBDError(ValueError):
    """Bad RGB-D input: one line naming the file and the problem."""


def _exists(path: Path, what: str) -> Path:
    path = Path(path).expanduser()
    if not path.exists():
        raise RGBDError(f"{path}: {what} file not found")
    if path.is_dir():
        raise RGBDError(f"{path}: is a folder, expected a {what} file")
    return path


def read_rgb(path, what: str = "RGB") -> np.ndarray:
    """An image file -> ``(H, W, 3)`` uint8 RGB (Pillow; alpha dropped, grey replicated)."""
    path = _exists(path, what)
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode not in ("RGB", "RGBA", "L", "P", "LA", "CMYK", "YCbCr"):
                raise RGBDError(f"{path}: {what} image has pixel mode {im.mode!r}, expected 8-bit colour")
            return np.asarray(im.convert("RGB"))
    except RGBDError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise RGBDError(f"{path}: unreadable or truncated {what} image ({e})") from None


def _load_depth_array(path: Path) -> np.ndarray:
    suffix = path.suffix.lower()
    if suffix not in DEPTH_SUFFIXES:
        raise RGBDError(f"{path}: unknown depth format {suffix!r}; expected one of {', '.join(DEPTH_SUFFIXES)}")
    try:
        if suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
        elif suffix == ".png":
            with Image.open(path) as im:
                im.load()
                if im.mode in ("RGB", "RGBA", "P", "L", "LA"):
                    raise RGBDError(f"{path}: depth PNG is 8-bit ({im.mode}); expected a single-channel "
                                    f"16-bit PNG in millimetres")
                arr = np.asarray(im)
        else:
            arr = tifffile.imread(path)
    except RGBDError:
        raise
    except Exception as e:  # numpy, Pillow and tifffile raise ValueError/OSError/... on damage
        raise RGBDError(f"{path}: unreadable or truncated depth file ({type(e).__name__}: {e})") from None
    arr = np.squeeze(np.asarray(arr))
    if arr.ndim != 2:
        raise RGBDError(f"{path}: depth has shape {arr.shape}, expected one channel (H, W)")
    if arr.dtype.kind not in "fiub" or arr.dtype.kind == "b":
        raise RGBDError(f"{path}: depth of type {arr.dtype}, expected numbers")
    return arr


def depth_unit(arr: np.ndarray) -> str:
    """The unit :data:`UNIT_RULE` reads ``arr`` in (``"m"`` or ``"mm"``)."""
    if arr.dtype.kind in "iu":
        return "mm"
    v = arr[np.isfinite(arr) & (arr > 0)]
    return "mm" if len(v) and float(np.median(v)) > MM_MEDIAN_ABOVE else "m"


def to_metres(arr: np.ndarray, path, unit: str | None = None) -> tuple[np.ndarray, str]:
    """A depth array in ``unit`` (None: :func:`depth_unit`) -> ``(float32 metres, 0 = no data;
    the unit read)``, checked as the module docstring says."""
    detected = unit is None
    if unit is None:
        unit = depth_unit(arr)
    if unit not in DEPTH_UNITS:
        raise RGBDError(f"{path}: depth unit {unit!r}; expected one of {sorted(DEPTH_UNITS)}")
    d = np.asarray(arr, dtype=np.float64)
    finite = np.isfinite(d)
    if not finite.any():
        raise RGBDError(f"{path}: depth is NaN everywhere (no data)")
    if (d[finite] < 0).any():
        raise RGBDError(f"{path}: {int((d[finite] < 0).sum())} negative depth values")
    d = np.where(finite, d, 0.0) * DEPTH_UNITS[unit]
    valid = d > 0
    if not valid.any():
        raise RGBDError(f"{path}: depth is zero everywhere (no data)")
    med = float(np.median(d[valid]))
    lo, hi = PLAUSIBLE_M
    if not lo <= med <= hi:
        how = "detected by the rule: " + UNIT_RULE if detected else "as given"
        other = "mm" if unit == "m" else "m"
        raise RGBDError(f"{path}: median depth {med:.4g} m reading the pixels as {unit} ({how}) is not a camera "
                        f"distance ({lo:g} to {hi:g} m); is the unit {other}?")
    return d.astype(np.float32), unit


def read_depth(path, unit: str | None = None) -> tuple[np.ndarray, str]:
    """A depth file (``.tiff``/``.tif``, ``.png``, ``.npy``) -> ``(H, W)`` float32 metres and the
    unit read (given, or by :data:`UNIT_RULE`)."""
    path = _exists(path, "depth")
    return to_metres(_load_depth_array(path), path, unit)


@dataclass(frozen=True)
class Frame:
    """One RGB-D image in the search's frame: ``rgb (480, 640, 3)`` uint8, ``depth (480, 640)``
    float32 metres, ``background`` (same size as ``rgb``) or None; ``size`` the file's
    ``(width, height)``; ``scale`` = file pixels per search pixel (1.0 for a 640x480 file)."""
    rgb: np.ndarray
    depth: np.ndarray
    background: np.ndarray | None
    size: tuple
    scale: float
    unit: str = "m"
    rgb_path: str = ""
    depth_path: str = ""

    def to_original(self, rects: np.ndarray) -> np.ndarray:
        """Rectangle vertices ``(..., 2)`` in the search frame -> the file's pixel coordinates
        (pixel centres at integers, as :func:`cv2.resize` aligns them)."""
        rects = np.asarray(rects, dtype=np.float64)
        return rects if self.scale == 1.0 else (rects + 0.5) * self.scale - 0.5


def to_search_frame(rgb: np.ndarray, depth: np.ndarray, background: np.ndarray | None = None,
                    where: str = "RGB image") -> tuple[np.ndarray, np.ndarray, np.ndarray | None, float]:
    """``(rgb, depth, background, scale)`` resized to 640x480 as the module docstring says;
    ``scale`` = file pixels per search pixel."""
    H, W = rgb.shape[:2]
    if (W, H) == (IMAGE_WIDTH, IMAGE_HEIGHT):
        return rgb, depth, background, 1.0
    if W * IMAGE_HEIGHT != H * IMAGE_WIDTH:
        raise RGBDError(f"{where}: image is {W}x{H}, not 4:3; crop it to 4:3 (e.g. {H * 4 // 3}x{H}) or "
                        f"resize it to {IMAGE_WIDTH}x{IMAGE_HEIGHT} first")
    size = (IMAGE_WIDTH, IMAGE_HEIGHT)
    rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_LINEAR)
    depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
    if background is not None:
        background = cv2.resize(background, size, interpolation=cv2.INTER_LINEAR)
    return rgb, depth, background, W / IMAGE_WIDTH


def read_frame(rgb_path, depth_path, unit: str | None = None, background_path=None) -> Frame:
    """Read an RGB image, its depth (and an optional object-free background image of the same
    scene) and bring them into the search's frame (:func:`to_search_frame`)."""
    rgb = read_rgb(rgb_path)
    depth, unit = read_depth(depth_path, unit)
    if depth.shape != rgb.shape[:2]:
        raise RGBDError(f"{depth_path}: depth is {depth.shape[1]}x{depth.shape[0]}, the RGB image "
                        f"{Path(rgb_path).name} is {rgb.shape[1]}x{rgb.shape[0]}")
    bg = None
    if background_path is not None:
        bg = read_rgb(background_path, "background")
        if bg.shape != rgb.shape:
            raise RGBDError(f"{background_path}: background is {bg.shape[1]}x{bg.shape[0]}, the RGB image "
                            f"{Path(rgb_path).name} is {rgb.shape[1]}x{rgb.shape[0]}")
    H, W = rgb.shape[:2]
    rgb, depth, bg, scale = to_search_frame(rgb, depth, bg, str(rgb_path))
    return Frame(rgb, depth, bg, (W, H), scale, unit, str(rgb_path), str(depth_path))
