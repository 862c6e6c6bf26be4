"""Cornell's ASCII point clouds (``pcdNNNN.txt``): reader, writer, image views.

Format (docs/method.md s.2): a PCD v0.7
header *without* a ``VERSION`` line::

    # .PCD v.7 - Point Cloud Data file format
    FIELDS x y z rgb index
    SIZE 4 4 4 4 4
    TYPE F F F F U
    COUNT 1 1 1 1 1
    WIDTH n
    HEIGHT 1
    VIEWPOINT 0 0 0 1 0 0 0
    POINTS n
    DATA ascii

then ``n`` rows ``x y z rgb index``: coordinates in millimetres in the camera
frame, ``rgb`` 0, ``index`` the 0-based pixel of the point in the 640x480 image
(``row = index // 640``, ``col = index % 640``). Only pixels with a depth
measurement have a row.

:func:`read_pcd` parses the body with pandas' C tokenizer (about 0.1 s for
300k points, against several seconds for ``np.loadtxt``); any anomaly sends the
file to a line-by-line validator that names the file, the line and the problem
in a :class:`PointCloudFormatError`. :func:`write_pcd` formats all rows with
one C-level ``%`` operation and writes atomically.
"""
from __future__ import annotations

import io
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

IMAGE_HEIGHT = 480
IMAGE_WIDTH = 640

HEADER_COMMENT = "# .PCD v.7 - Point Cloud Data file format"
FIELDS = ("x", "y", "z", "rgb", "index")
_REQUIRED = ("FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_OPTIONAL = ("VERSION",)


class PointCloudFormatError(ValueError):
    """A ``pcdNNNN.txt`` that does not follow Cornell's ASCII PCD format.

    The message always starts with the file's path and then names the problem.
    """

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


# --------------------------------------------------------------------------- reading
def _parse_header(path: Path, raw: bytes) -> tuple[dict, int, int]:
    """Header keys -> tokens, the byte offset of the body and the body's first line number."""
    header: dict[str, list[str]] = {}
    pos = 0
    lineno = 0
    while True:
        if pos >= len(raw):
            raise PointCloudFormatError(path, "no DATA line: the header never ends")
        end = raw.find(b"\n", pos)
        end = len(raw) if end < 0 else end
        line_b = raw[pos:end]
        pos = end + 1
        lineno += 1
        try:
            line = line_b.decode("ascii").strip()
        except UnicodeDecodeError:
            raise PointCloudFormatError(path, f"header line {lineno} is not ASCII text") from None
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        if key not in _REQUIRED and key not in _OPTIONAL:
            raise PointCloudFormatError(path, f"header line {lineno}: unknown header key {key!r} "
                                              f"(expected one of {', '.join(_REQUIRED)})")
        if key in header:
            raise PointCloudFormatError(path, f"header line {lineno}: duplicate header key {key}")
        if not values:
            raise PointCloudFormatError(path, f"header line {lineno}: {key} has no value")
        header[key] = values
        if key == "DATA":
            return header, pos, lineno + 1


def _header_int(path: Path, header: dict, key: str) -> int:
    vals = header[key]
    if len(vals) != 1 or not vals[0].isdigit():
        raise PointCloudFormatError(path, f"malformed {key} line: {' '.join(vals)!r} (want one non-negative integer)")
    return int(vals[0])


def _check_header(path: Path, header: dict) -> tuple[list[str], int]:
    """Validate the header; return the field names and the point count."""
    missing = [k for k in _REQUIRED if k not in header]
    if missing:
        raise PointCloudFormatError(path, f"header is missing {', '.join(missing)}")
    data = header["DATA"]
    if len(data) != 1 or data[0].lower() != "ascii":
        raise PointCloudFormatError(path, f"DATA is {' '.join(data)!r}; only 'ascii' is supported")
    fields = header["FIELDS"]
    for need in ("x", "y", "z", "index"):
        if need not in fields:
            raise PointCloudFormatError(path, f"FIELDS {' '.join(fields)!r} lack {need!r}")
    if len(set(fields)) != len(fields):
        raise PointCloudFormatError(path, f"FIELDS {' '.join(fields)!r} repeat a name")
    for key in ("SIZE", "TYPE", "COUNT"):
        if len(header[key]) != len(fields):
            raise PointCloudFormatError(path, f"{key} has {len(header[key])} entries for {len(fields)} FIELDS")
    if any(c != "1" for c in header["COUNT"]):
        raise PointCloudFormatError(path, f"COUNT {' '.join(header['COUNT'])!r}: only COUNT 1 per field is supported")
    if any(t not in ("F", "U", "I") for t in header["TYPE"]):
        raise PointCloudFormatError(path, f"TYPE {' '.join(header['TYPE'])!r}: entries must be F, U or I")
    if len(header["VIEWPOINT"]) != 7:
        raise PointCloudFormatError(path, f"VIEWPOINT needs 7 numbers, got {len(header['VIEWPOINT'])}")
    try:
        [float(v) for v in header["VIEWPOINT"]]
    except ValueError:
        raise PointCloudFormatError(path, f"VIEWPOINT {' '.join(header['VIEWPOINT'])!r} is not numeric") from None
    width = _header_int(path, header, "WIDTH")
    height = _header_int(path, header, "HEIGHT")
    points = _header_int(path, header, "POINTS")
    if width * height != points:
        raise PointCloudFormatError(path, f"WIDTH*HEIGHT = {width}*{height} != POINTS = {points}")
    return fields, points


def _validate_body_slow(path: Path, body: bytes, first_line: int, ncols: int) -> np.ndarray:
    """Line-by-line parse used only when the fast path saw an anomaly: names the bad line."""
    rows = []
    for k, line in enumerate(body.splitlines()):
        toks = line.split()
        if not toks:
            continue
        lineno = first_line + k
        if len(toks) != ncols:
            raise PointCloudFormatError(path, f"line {lineno}: {len(toks)} columns, expected {ncols}")
        try:
            rows.append([float(t) for t in toks])
        except ValueError:
            bad = next(t for t in toks if not _is_float(t))
            raise PointCloudFormatError(path, f"line {lineno}: non-numeric value {bad.decode(errors='replace')!r}") from None
    return np.array(rows, dtype=np.float64).reshape(-1, ncols)


def _is_float(tok: bytes) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def _parse_body(path: Path, body: bytes, first_line: int, ncols: int) -> np.ndarray:
    """(rows, ncols) float64 from the ASCII body; fast C path, slow exact path on anomalies."""
    if not body.strip():
        return np.zeros((0, ncols))
    import pandas as pd
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            df = pd.read_csv(io.BytesIO(body), sep=r"\s+", header=None, names=range(ncols),
                             index_col=False, engine="c", dtype=np.float64)
        values = df.to_numpy(dtype=np.float64)
        if values.shape[1] == ncols and not np.isnan(values).any():
            return values
    except Exception:
        pass
    return _validate_body_slow(path, body, first_line, ncols)


def read_pcd(path) -> dict:
    """Read a Cornell ASCII PCD file.

    Returns ``{"xyz": (n, 3) float32 millimetres, "index": (n,) int64 pixel index,
    "rgb": (n,) float32 (0 when the file has no rgb field), "fields": [...],
    "path": str}``. Rows with a non-finite coordinate (PCL's NaN for "no
    measurement") are dropped; their count is ``"dropped_nonfinite"``.

    Raises :class:`PointCloudFormatError` (naming the file) for a missing or
    malformed header line, no ``DATA`` line, ``DATA`` other than ascii, a row
    count different from ``POINTS``, a row with the wrong number of columns,
    a non-numeric value, or an index that is not an integer pixel of the
    640x480 image.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise PointCloudFormatError(path, f"cannot read file ({e.strerror or e})") from None
    header, offset, first_line = _parse_header(path, raw)
    fields, points = _check_header(path, header)
    ncols = len(fields)
    values = _parse_body(path, raw[offset:], first_line, ncols)
    if values.shape[0] != points:
        raise PointCloudFormatError(path, f"{values.shape[0]} data rows but POINTS says {points}")
    col = {name: values[:, i] for i, name in enumerate(fields)}
    index = col["index"]
    if not np.isfinite(index).all() or (index != np.round(index)).any():
        k = int(np.flatnonzero(~np.isfinite(index) | (index != np.round(index)))[0])
        raise PointCloudFormatError(path, f"data row {k + 1}: index {index[k]!r} is not an integer")
    outside = (index < 0) | (index >= IMAGE_HEIGHT * IMAGE_WIDTH)
    if outside.any():
        k = int(np.flatnonzero(outside)[0])
        raise PointCloudFormatError(path, f"data row {k + 1}: index {int(index[k])} outside the "
                                          f"{IMAGE_WIDTH}x{IMAGE_HEIGHT} image")
    xyz = np.stack([col["x"], col["y"], col["z"]], axis=1)
    finite = np.isfinite(xyz).all(axis=1)
    rgb = col["rgb"] if "rgb" in col else np.zeros(len(index))
    return {
        "xyz": xyz[finite].astype(np.float32),
        "index": index[finite].astype(np.int64),
        "rgb": rgb[finite].astype(np.float32),
        "fields": list(fields),
        "dropped_nonfinite": int((~finite).sum()),
        "path": str(path),
    }


# --------------------------------------------------------------------------- writing
def format_pcd(xyz_mm, index, decimals: int = 3) -> str:
    """The complete file text for :func:`write_pcd` (header + one row per point)."""
    xyz = np.asarray(xyz_mm, dtype=np.float64).reshape(-1, 3)
    index = np.asarray(index).reshape(-1)
    if len(index) != len(xyz):
        raise ValueError(f"{len(xyz)} points but {len(index)} indices")
    if not np.isfinite(xyz).all():
        raise ValueError("xyz holds non-finite values")
    if len(index) and (index.min() < 0 or index.max() >= IMAGE_HEIGHT * IMAGE_WIDTH):
        raise ValueError("index outside the 640x480 image")
    n = len(xyz)
    header = (f"{HEADER_COMMENT}\nFIELDS x y z rgb index\nSIZE 4 4 4 4 4\nTYPE F F F F U\n"
              f"COUNT 1 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA ascii\n")
    flat = np.empty((n, 4), dtype=np.float64)      # one C-level % over all rows ('%d' takes floats)
    flat[:, :3] = np.round(xyz, decimals) + 0.0     # + 0.0 turns -0.0 into 0.0
    flat[:, 3] = index
    row = f"%.{decimals}f %.{decimals}f %.{decimals}f 0 %d\n"
    return header + (row * n) % tuple(flat.ravel().tolist())


def write_pcd(path, xyz_mm, index, decimals: int = 3) -> Path:
    """Write points (mm, camera frame) with their pixel indices in Cornell's format.

    Coordinates are written with ``decimals`` digits after the point; the file
    appears atomically (a temporary file in the same folder, then ``os.replace``).
    """
    path = Path(path)
    text = format_pcd(xyz_mm, index, decimals)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="\n") as fh:
            fh.write(text)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


# --------------------------------------------------------------------------- image views
def pcd_to_images(cloud: dict, height: int = IMAGE_HEIGHT, width: int = IMAGE_WIDTH):
    """Organise a cloud on the image grid: ``(xyz (H, W, 3) float32 metres, valid (H, W) bool)``.

    Each point lands at its ``index`` pixel (row = index // width, col = index % width);
    pixels without a point are 0 and not valid. Lenz's depth channel is ``xyz[..., 2]``.
    """
    index = np.asarray(cloud["index"], dtype=np.int64)
    pts = np.asarray(cloud["xyz"], dtype=np.float32) / np.float32(1000.0)
    if len(index) and (index.min() < 0 or index.max() >= height * width):
        raise ValueError(f"index outside the {width}x{height} image")
    xyz = np.zeros((height * width, 3), dtype=np.float32)
    valid = np.zeros(height * width, dtype=bool)
    xyz[index] = pts
    valid[index] = True
    return xyz.reshape(height, width, 3), valid.reshape(height, width)


def range_image(xyz) -> np.ndarray:
    """Distance from the camera origin, sqrt(x^2 + y^2 + z^2), per pixel (metres; 0 where no point).

    This is what the mirrors' ``d.tiff`` files hold (docs/method.md s.2).
    """
    xyz = np.asarray(xyz, dtype=np.float32)
    return np.sqrt((xyz.astype(np.float64) ** 2).sum(axis=-1)).astype(np.float32)


def z_image(xyz) -> np.ndarray:
    """The camera-frame z coordinate per pixel (metres; 0 where no point): Lenz's depth."""
    return np.asarray(xyz, dtype=np.float32)[..., 2].copy()
