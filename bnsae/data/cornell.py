"""Reader for Cornell Grasping Dataset roots (the real files, or the synthetic twin).

Layout (Cornell Robot Learning Lab release; see docs/method.md s.2):
folders ``01``..``10`` holding per image ``pcdNNNNr.png`` (RGB), ``pcdNNNNd.tiff``
(depth, metres) and/or ``pcdNNNN.txt`` (ASCII PCD point cloud, mm, ``index`` =
pixel), ``pcdNNNNcpos.txt`` / ``pcdNNNNcneg.txt`` (grasp rectangles, four
``x y`` lines each), plus ``backgrounds/pcdbNNNNr.png`` and ``z.txt`` (image to
object and background) or ``backgroundMapping.txt``. A root that holds the
``pcdNNNN*`` files directly is accepted too.

Depth definition: **range** in metres, the distance of each point from the
point-cloud origin, 0 where there is no data. That is what the ``d.tiff`` files
of the public mirrors hold; for roots with point clouds, range is formed from
x, y, z so both kinds of root give the same quantity. Lenz's original code used
the z coordinate instead; ``load_depth(rec, source="z")`` gives it where a
point cloud exists.

Quirks handled: CRLF line endings and trailing spaces, empty ``cneg`` files,
rectangles with ``NaN`` vertices (dropped and counted), zero-area rectangles and
rectangles wholly outside the image (dropped and counted), rectangles partly
outside the image (kept, counted), images without any depth file (counted;
unusable for features). Malformed input (missing or truncated image files, an
image that is not 640x480, a rectangle file whose line count is not a multiple
of 4 or with non-numeric values, a malformed point cloud) raises
:class:`CornellFormatError` naming the file and the problem.
"""
from __future__ import annotations

import dataclasses
import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import IMAGE_HEIGHT, IMAGE_WIDTH
from ..rectangles import (polygon_area, rect_params,  # noqa: F401  (rect_params, rects_from_params: re-exported)
                          rects_from_params)

_ID_RE = re.compile(r"^pcd(\d{4})(r\.png|d\.tiff|cpos\.txt|cneg\.txt|\.txt)$")
_BG_RE = re.compile(r"^pcdb_?(\d{4})r?(\.png)?$")


from ..paper import PAPER_OBJECTS  # noqa: E402,F401  Table II/IV objects -> z.txt names (re-exported)


class CornellFormatError(ValueError):
    """Malformed Cornell input; the message names the file and the problem."""


_FILE_DIGESTS: dict = {}        # (path, size, mtime_ns) -> sha256 of the bytes: each file read once a process


def file_sha256(path) -> str:
    """SHA-256 (hex) of one file's bytes, remembered for the process while the file's size and
    modification time stay the same (as ``make`` judges a file: a same-size rewrite within the file
    system's timestamp granularity goes unseen)."""
    path = Path(path)
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    digest = _FILE_DIGESTS.get(key)
    if digest is None:
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        digest = _FILE_DIGESTS[key] = h.hexdigest()
    return digest


def content_sha256(root) -> str:
    """SHA-256 (hex) of the content of every file under ``root``: each file's relative name, size
    and :func:`file_sha256`, in sorted order. The same files anywhere on disk, under any
    modification time (a fresh clone, data provisioned again), give the same hash; one changed
    byte or a renamed file changes it. The 61-image sample (102 MB) hashes in about 0.12 s, then
    0.01 s from the per-file memo. A saved detector records it as its training data's hash."""
    root = Path(root)
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(f"{p.relative_to(root).as_posix()}\0{p.stat().st_size}\0{file_sha256(p)}\n".encode())
    return h.hexdigest()


def root_fingerprint(root) -> str:
    """The data part of every cache key: :func:`content_sha256`, shortened to 20 hex digits, so
    that caches computed on one copy of the files serve any other."""
    return content_sha256(root)[:20]


# --------------------------------------------------------------------------- rectangles
def read_rectangles(path: Path) -> tuple[np.ndarray, int]:
    """Parse a ``cpos``/``cneg`` file: ``(rects (K,4,2) float64, n_nan_dropped)``.

    Four ``x y`` lines per rectangle; blank lines, CRLF endings and trailing
    spaces are tolerated. A rectangle with any ``NaN`` vertex is dropped and
    counted. Anything else that is not a number is an error.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise CornellFormatError(f"{path}: cannot read rectangle file ({e.strerror or e})") from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 2:
            raise CornellFormatError(f"{path}:{lineno}: expected 2 numbers 'x y', got {line.strip()!r}")
        try:
            rows.append((float(parts[0]), float(parts[1])))
        except ValueError:
            raise CornellFormatError(f"{path}:{lineno}: non-numeric value in {line.strip()!r}") from None
    if len(rows) % 4:
        raise CornellFormatError(f"{path}: {len(rows)} vertex lines, not a multiple of 4")
    pts = np.asarray(rows, dtype=np.float64).reshape(-1, 4, 2)
    if np.isinf(pts).any():
        raise CornellFormatError(f"{path}: infinite vertex coordinate")
    nan = np.isnan(pts).any(axis=(1, 2))
    return pts[~nan], int(nan.sum())


# --------------------------------------------------------------------------- records
@dataclass
class ImageRecord:
    """One Cornell image: its files, rectangles and object (no pixel data)."""
    image_id: int
    rgb_path: Path
    depth_path: Path | None
    pcd_path: Path | None
    pos_path: Path | None
    neg_path: Path | None
    pos: np.ndarray                      # (P, 4, 2) usable positive rectangles
    neg: np.ndarray                      # (Q, 4, 2) usable negative rectangles
    object_id: int | None = None
    object_name: str | None = None
    background_path: Path | None = None

    @property
    def has_depth(self) -> bool:
        return self.depth_path is not None or self.pcd_path is not None

    @property
    def name(self) -> str:
        return f"pcd{self.image_id:04d}"


@dataclass
class LoadReport:
    """Counts from scanning a root (the ``data check`` report)."""
    root: str
    images: int = 0                      # every image found, with or without depth
    objects: int = 0                     # distinct object ids (z.txt), 0 if unknown
    positive: int = 0                    # usable rectangles
    negative: int = 0
    dropped_nan: int = 0                 # rectangles with NaN vertices
    dropped_degenerate: int = 0          # zero-area rectangles
    dropped_outside: int = 0             # rectangles wholly outside the image
    partly_outside: int = 0              # kept; pixels outside the image are masked
    no_depth: int = 0                    # images with neither d.tiff nor point cloud
    empty_files: int = 0                 # empty cpos/cneg files
    missing_rect_files: int = 0          # images lacking a cpos or cneg file
    point_clouds: int = 0
    backgrounds: int = 0
    images_without_object: int = 0       # not listed in z.txt
    bad_images: int = 0                  # images with a bad file: no record, rectangles not counted
    details: list = field(default_factory=list)   # one line per dropped rectangle / odd file
    bad_files: list = field(default_factory=list)  # {"file", "problem"}: load_dataset(strict=False), data check

    def as_dict(self, with_details: bool = False) -> dict:
        d = dataclasses.asdict(self)
        if not with_details:
            d.pop("details")
            d.pop("bad_files")
        return d

    def add_bad(self, path, problem: str) -> None:
        """Record a bad file (``problem`` without the path)."""
        self.bad_files.append({"file": str(path), "problem": problem})

    def summary(self) -> str:
        d = self.as_dict()
        return "\n".join(f"{k:>22}: {v}" for k, v in d.items())


# --------------------------------------------------------------------------- z.txt
def _background_file(root: Path, token: str) -> Path | None:
    m = _BG_RE.match(Path(token).name)
    if not m:
        return None
    for d in (root / "backgrounds", root):
        p = d / f"pcdb{m.group(1)}r.png"
        if p.is_file():
            return p
    return None


def _read_object_map(root: Path) -> dict[int, tuple[int, str, str | None]]:
    """``image id -> (object id, object name, background token)`` from z.txt."""
    out: dict[int, tuple[int, str, str | None]] = {}
    for cand in (root / "z.txt", root.parent / "z.txt"):
        if cand.is_file():
            for lineno, line in enumerate(cand.read_text().splitlines(), 1):
                parts = line.split()
                if not parts:
                    continue
                if len(parts) < 3:
                    raise CornellFormatError(f"{cand}:{lineno}: expected 'image_id object_id name [background]'")
                try:
                    iid, oid = int(parts[0]), int(parts[1])
                except ValueError:
                    raise CornellFormatError(f"{cand}:{lineno}: non-numeric image or object id") from None
                out.setdefault(iid, (oid, parts[2], parts[3] if len(parts) > 3 else None))
            break
    return out


def _read_background_mapping(root: Path) -> dict[int, str]:
    """``backgroundMapping.txt`` of the original release: ``pcd0100r.png pcdb0002r.png``."""
    for cand in (root / "backgroundMapping.txt", root / "backgrounds" / "backgroundMapping.txt"):
        if cand.is_file():
            out = {}
            for line in cand.read_text().splitlines():
                parts = line.split()
                m = _ID_RE.match(parts[0]) if len(parts) >= 2 else None
                if m:
                    out[int(m.group(1))] = parts[1]
            return out
    return {}


# --------------------------------------------------------------------------- dataset
class CornellDataset:
    """A scanned Cornell-format root: records and report; pixels load on demand."""

    def __init__(self, root: Path, records: list[ImageRecord], report: LoadReport):
        self.root = Path(root)
        self.records = records
        self.report = report
        self._by_id = {r.image_id: i for i, r in enumerate(records)}

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> ImageRecord:
        return self.records[i]

    def __repr__(self) -> str:
        r = self.report
        return (f"CornellDataset({self.root}, images={r.images}, objects={r.objects}, "
                f"positive={r.positive}, negative={r.negative})")

    def record(self, image_id: int) -> ImageRecord:
        return self.records[self._by_id[image_id]]

    def subset(self, image_ids) -> "CornellDataset":
        """A view with only the given images (same report object, for provenance)."""
        ids = set(int(i) for i in image_ids)
        return CornellDataset(self.root, [r for r in self.records if r.image_id in ids], self.report)

    # -- rectangles -----------------------------------------------------------
    def rectangles(self):
        """One row per usable rectangle: positives then negatives, image by image."""
        import pandas as pd
        rows = []
        for r in self.records:
            for k in range(len(r.pos)):
                rows.append((r.image_id, k, 1, r.object_id, r.object_name))
            for k in range(len(r.neg)):
                rows.append((r.image_id, len(r.pos) + k, 0, r.object_id, r.object_name))
        return pd.DataFrame(rows, columns=["image_id", "rect_index", "label", "object_id", "object_name"])

    def all_rects(self) -> np.ndarray:
        """All usable rectangles ``(N, 4, 2)`` in :meth:`rectangles` order."""
        parts = [np.concatenate([r.pos, r.neg]) for r in self.records]
        return np.concatenate(parts).reshape(-1, 4, 2) if parts else np.zeros((0, 4, 2))

    # -- pixels -----------------------------------------------------------------
    @staticmethod
    def _read_png(path: Path, decode_only: bool = False) -> np.ndarray | None:
        """RGB ``(480, 640, 3)`` uint8; ``decode_only``: decode every pixel, build no array (checks)."""
        from PIL import Image
        try:
            with Image.open(path) as im:
                size = im.size
                if size == (IMAGE_WIDTH, IMAGE_HEIGHT):
                    im.load()
                    arr = None if decode_only else np.asarray(im.convert("RGB"))
        except FileNotFoundError:
            raise CornellFormatError(f"{path}: file not found") from None
        except Exception as e:  # PIL raises OSError/SyntaxError/ValueError on damage
            raise CornellFormatError(f"{path}: unreadable or truncated PNG ({e})") from None
        if size != (IMAGE_WIDTH, IMAGE_HEIGHT):
            raise CornellFormatError(f"{path}: image is {size[0]}x{size[1]}, expected {IMAGE_WIDTH}x{IMAGE_HEIGHT}")
        return arr

    def load_rgb(self, rec: ImageRecord) -> np.ndarray:
        """RGB ``(480, 640, 3)`` uint8."""
        return self._read_png(rec.rgb_path)

    def load_background(self, rec: ImageRecord) -> np.ndarray | None:
        """The object-free background image of ``rec``, or None if unknown."""
        return None if rec.background_path is None else self._read_png(rec.background_path)

    def load_points(self, rec: ImageRecord) -> np.ndarray | None:
        """Per-pixel camera-frame points ``(480, 640, 3)`` float32 metres, NaN where none.

        None when the image has no point cloud file.
        """
        if rec.pcd_path is None:
            return None
        from .pointcloud import PointCloudFormatError, pcd_to_images, read_pcd
        try:
            xyz, valid = pcd_to_images(read_pcd(rec.pcd_path), IMAGE_HEIGHT, IMAGE_WIDTH)
        except PointCloudFormatError as e:
            raise CornellFormatError(str(e)) from None
        xyz = xyz.astype(np.float32, copy=True)
        xyz[~valid] = np.nan
        return xyz

    def load_depth(self, rec: ImageRecord, source: str = "range") -> np.ndarray | None:
        """Depth ``(480, 640)`` float32 metres, 0 = no data; None if the image has none.

        ``source="range"`` (default): the ``d.tiff`` if present, else the range
        ``sqrt(x^2 + y^2 + z^2)`` of the point cloud. ``source="z"``: the point
        cloud's z (Lenz); requires a point cloud.
        """
        if source not in ("range", "z"):
            raise ValueError(f"depth source must be 'range' or 'z', not {source!r}")
        if source == "range" and rec.depth_path is not None:
            depth = self._read_tiff(rec.depth_path)
            where = rec.depth_path
        elif rec.pcd_path is not None:
            xyz = self.load_points(rec)
            valid = np.isfinite(xyz).all(-1)
            d = np.linalg.norm(xyz, axis=-1) if source == "range" else xyz[..., 2]
            depth = np.where(valid, d, 0).astype(np.float32)
            where = rec.pcd_path
        elif source == "z":
            raise CornellFormatError(f"{rec.rgb_path}: depth source 'z' needs a point cloud pcd{rec.image_id:04d}.txt")
        else:
            return None
        return check_depth_values(depth, where)

    @staticmethod
    def _read_tiff(path: Path) -> np.ndarray:
        import tifffile
        try:
            arr = tifffile.imread(path)
        except FileNotFoundError:
            raise CornellFormatError(f"{path}: file not found") from None
        except Exception as e:
            raise CornellFormatError(f"{path}: unreadable or truncated TIFF ({e})") from None
        arr = np.squeeze(arr)
        if arr.ndim == 3 and arr.shape[:2] == (IMAGE_HEIGHT, IMAGE_WIDTH):
            raise CornellFormatError(f"{path}: depth has {arr.shape[2]} channels, expected one")
        if arr.shape != (IMAGE_HEIGHT, IMAGE_WIDTH):
            raise CornellFormatError(f"{path}: depth is {arr.shape}, expected ({IMAGE_HEIGHT}, {IMAGE_WIDTH})")
        if arr.dtype.kind != "f":
            raise CornellFormatError(f"{path}: depth is {arr.dtype}, expected float metres")
        return arr.astype(np.float32, copy=False)


def check_depth_values(depth: np.ndarray, where) -> np.ndarray:
    """Depth must be finite, non-negative (0 = no data) and not all 0; returns it unchanged."""
    bad = ~np.isfinite(depth)
    if bad.any():
        raise CornellFormatError(f"{where}: depth holds {int(bad.sum())} NaN/inf values")
    if (depth < 0).any():
        raise CornellFormatError(f"{where}: negative depth values")
    if not depth.any():
        raise CornellFormatError(f"{where}: depth is zero everywhere (no data)")
    return depth


def _split_error(e: Exception) -> tuple[str, str]:
    """``"path[:line]: problem"`` -> ``(path, problem)`` (the loaders' message format)."""
    msg = str(e)
    head, sep, problem = msg.partition(": ")
    if not sep:
        return "", msg
    path, _, line = head.rpartition(":")
    if path and line.isdigit():
        return path, f"line {line}: {problem}"
    return head, problem


def _image_files(root: Path) -> dict[int, dict[str, Path]]:
    files: dict[int, dict[str, Path]] = {}
    dirs = [root] + sorted(p for p in root.iterdir() if p.is_dir() and p.name != "backgrounds")
    for d in dirs:
        for p in d.iterdir():
            m = _ID_RE.match(p.name)
            if m and p.is_file():
                iid = int(m.group(1))
                kind = m.group(2)
                slot = files.setdefault(iid, {})
                if kind in slot:
                    raise CornellFormatError(f"{p}: image id {iid:04d} appears twice (also {slot[kind]})")
                slot[kind] = p
    return files


def _check_rects(rects: np.ndarray, path: Path, report: LoadReport) -> np.ndarray:
    """Drop zero-area and wholly-outside rectangles (counted); count partial ones."""
    if len(rects) == 0:
        return rects
    area = polygon_area(rects)
    degenerate = area < 1e-6
    x, y = rects[..., 0], rects[..., 1]
    outside = (x.max(1) < 0) | (y.max(1) < 0) | (x.min(1) > IMAGE_WIDTH - 1) | (y.min(1) > IMAGE_HEIGHT - 1)
    partly = ~outside & ((x.min(1) < 0) | (y.min(1) < 0) | (x.max(1) > IMAGE_WIDTH - 1) | (y.max(1) > IMAGE_HEIGHT - 1))
    for k in np.flatnonzero(degenerate):
        report.details.append(f"{path}: rectangle {k} has zero area, dropped")
    for k in np.flatnonzero(outside & ~degenerate):
        report.details.append(f"{path}: rectangle {k} lies outside the image, dropped")
    report.dropped_degenerate += int(degenerate.sum())
    report.dropped_outside += int((outside & ~degenerate).sum())
    report.partly_outside += int((partly & ~degenerate).sum())
    return rects[~degenerate & ~outside]


def load_dataset(root, strict: bool = True) -> CornellDataset:
    """Scan a Cornell-format root: parse rectangles and z.txt, count everything.

    Loads no pixels (see :meth:`CornellDataset.load_rgb` and friends; the
    pixel checks are :mod:`bnsae.data.check`). ``strict`` (default): a
    malformed rectangle file or a missing RGB image raises
    :class:`CornellFormatError`. ``strict=False``: each is listed in
    ``report.bad_files``, its image gets no record and its rectangles are not
    counted (``report.bad_images``), and the scan goes on.
    """
    root = Path(root).expanduser()
    if not root.exists():
        raise CornellFormatError(f"{root}: dataset root does not exist")
    if not root.is_dir():
        raise CornellFormatError(f"{root}: dataset root is a file, not a folder")
    root = root.resolve()
    files = _image_files(root)
    if not files:
        raise CornellFormatError(f"{root}: no Cornell images (pcdNNNNr.png) found here or in its subfolders")
    objects = _read_object_map(root)
    bgmap = _read_background_mapping(root)
    report = LoadReport(root=str(root))
    records = []
    for iid in sorted(files):
        f = files[iid]
        if "r.png" not in f:
            some = next(iter(f.values()))
            err = CornellFormatError(f"{some.parent / f'pcd{iid:04d}r.png'}: RGB image missing "
                                     f"(other files of image {iid:04d} exist)")
            if strict:
                raise err
            report.add_bad(some.parent / f"pcd{iid:04d}r.png", str(err).split(": ", 1)[1])
            report.images += 1
            report.bad_images += 1
            continue
        try:
            parsed = {k: read_rectangles(f[k]) for k in ("cpos.txt", "cneg.txt") if k in f}
        except CornellFormatError as e:
            if strict:
                raise
            path, problem = _split_error(e)
            report.add_bad(path, problem)
            report.images += 1
            report.bad_images += 1
            continue
        rects = {}
        for kind in ("cpos.txt", "cneg.txt"):
            p = f.get(kind)
            if p is None:
                report.missing_rect_files += 1
                report.details.append(f"{f['r.png'].parent / f'pcd{iid:04d}{kind}'}: missing, no rectangles")
                rects[kind] = np.zeros((0, 4, 2))
                continue
            r, n_nan = parsed[kind]
            if n_nan:
                report.details.append(f"{p}: {n_nan} rectangle(s) with NaN vertices dropped")
            if len(r) == 0 and n_nan == 0:
                report.empty_files += 1
            report.dropped_nan += n_nan
            rects[kind] = _check_rects(r, p, report)
        oid, oname, bg = objects.get(iid, (None, None, None))
        if oid is None:
            report.images_without_object += 1
        bg = bg or bgmap.get(iid)
        rec = ImageRecord(
            image_id=iid, rgb_path=f["r.png"], depth_path=f.get("d.tiff"), pcd_path=f.get(".txt"),
            pos_path=f.get("cpos.txt"), neg_path=f.get("cneg.txt"),
            pos=rects["cpos.txt"], neg=rects["cneg.txt"], object_id=oid, object_name=oname,
            background_path=_background_file(root, bg) if bg else None)
        records.append(rec)
        report.images += 1
        report.positive += len(rec.pos)
        report.negative += len(rec.neg)
        report.no_depth += not rec.has_depth
        report.point_clouds += rec.pcd_path is not None
    report.objects = len({r.object_id for r in records if r.object_id is not None})
    bgdir = root / "backgrounds"
    report.backgrounds = len(list(bgdir.glob("pcdb*r.png"))) if bgdir.is_dir() else 0
    return CornellDataset(root, records, report)
