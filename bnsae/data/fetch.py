"""Fetch the real Cornell Grasping Dataset: download, unpack, verify, report.

The dataset's known homes (docs/method.md s.2): the original Cornell
site (``data01.tar.gz`` ... ``data10.tar.gz`` and ``backgrounds.zip``; offline
since about 2021), web-archive copies of those archives, and a Kaggle mirror
("cornell-grasp", which needs a Kaggle login: download it by hand and pass the
archive with ``--archive``). This module takes any list of archive URLs or
local archive files, unpacks ``.tar.gz``/``.tgz``/``.tar``/``.zip`` into the
target folder (refusing members that would escape it), then opens every file
with :func:`bnsae.data.check.check_root` and returns its load report; bad files
raise :class:`FetchError` and are listed in ``BAD_FILES.txt`` with the
archives to download again, the unpacked files left in place.

Each archive is downloaded to a ``.part`` file and renamed when complete, so
an interrupted download is never mistaken for a finished one.
"""
from __future__ import annotations

import shutil
import tarfile
import urllib.request
import zipfile
from pathlib import Path

from tqdm.auto import tqdm

from ..cache import atomic_write_text
from .check import check_root
from .cornell import CornellFormatError

ORIGINAL_BASE = "http://pr.cs.cornell.edu/grasping/rect_data/temp/"
ORIGINAL_ARCHIVES = [f"data{i:02d}.tar.gz" for i in range(1, 11)] + ["backgrounds.zip"]
WEB_ARCHIVE_PREFIX = "https://web.archive.org/web/2019/"


def default_urls(mirror: str = "original") -> list[str]:
    base = ORIGINAL_BASE if mirror == "original" else WEB_ARCHIVE_PREFIX + ORIGINAL_BASE
    return [base + name for name in ORIGINAL_ARCHIVES]


class FetchError(RuntimeError):
    pass


def download(url: str, dest_dir: Path, timeout: float = 60.0, progress: bool = True) -> Path:
    """Download ``url`` into ``dest_dir`` (skipped if already complete)."""
    dest_dir.mkdir(parents=True, exist_ok=True)
    name = Path(urllib.parse.urlparse(url).path).name or "archive"
    out = dest_dir / name
    if out.exists():
        return out
    part = out.with_name(out.name + ".part")
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp, open(part, "wb") as fh:
            total = int(resp.headers.get("Content-Length") or 0) or None
            with tqdm(total=total, unit="B", unit_scale=True, desc=name, disable=not progress) as bar:
                while chunk := resp.read(1 << 20):
                    fh.write(chunk)
                    bar.update(len(chunk))
    except Exception as e:
        part.unlink(missing_ok=True)
        raise FetchError(f"{url}: download failed ({e})") from None
    part.rename(out)
    return out


def _safe_target(base: Path, member: str) -> Path:
    target = (base / member).resolve()
    if base.resolve() not in target.parents and target != base.resolve():
        raise FetchError(f"archive member {member!r} would be written outside {base}")
    return target


def unpack(archive: Path, out: Path) -> None:
    """Unpack a tar or zip archive into ``out``, refusing path traversal."""
    archive = Path(archive)
    out.mkdir(parents=True, exist_ok=True)
    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as z:
                for m in z.namelist():
                    _safe_target(out, m)
                z.extractall(out)
        elif tarfile.is_tarfile(archive):
            with tarfile.open(archive) as t:
                for m in t.getmembers():
                    _safe_target(out, m.name)
                    if m.issym() or m.islnk():
                        raise FetchError(f"{archive}: link member {m.name!r} refused")
                t.extractall(out, filter="data")
        else:
            raise FetchError(f"{archive}: not a tar or zip archive")
    except (tarfile.TarError, zipfile.BadZipFile, EOFError, OSError) as e:
        raise FetchError(f"{archive}: damaged archive ({e})") from None


def _flatten_single_top(out: Path) -> None:
    """Archives that wrap everything in one folder (``processedData/``) are lifted."""
    entries = [p for p in out.iterdir() if not p.name.startswith(".")]
    if len(entries) == 1 and entries[0].is_dir() and not list(out.glob("pcd*")):
        inner = entries[0]
        if any(inner.glob("pcd*")) or any(p.is_dir() for p in inner.iterdir()):
            for p in inner.iterdir():
                shutil.move(str(p), out / p.name)
            inner.rmdir()


def fetch(out, urls: list[str] | None = None, archives: list[Path] | None = None,
          keep_archives: bool = False, progress: bool = True):
    """Download/unpack into ``out`` and verify; returns the load report."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dl_dir = out / ".downloads"
    files = [Path(a) for a in (archives or [])]
    for url in urls if urls is not None else ([] if archives else default_urls()):
        files.append(download(url, dl_dir, progress=progress))
    if not files:
        raise FetchError("nothing to fetch: give URLs or archives")
    for f in files:
        unpack(f, out)
    _flatten_single_top(out)
    if not keep_archives and dl_dir.exists():
        shutil.rmtree(dl_dir)
    try:
        ds = check_root(out, progress=progress)
    except CornellFormatError as e:
        raise FetchError(f"unpacked data does not look like Cornell: {e}") from None
    report = ds.report
    if report.bad_files:
        raise FetchError(_redownload_note(out, report.bad_files))
    return report


def archive_of(path: Path, root: Path) -> str:
    """The original archive that holds ``path`` (``01/...`` -> ``data01.tar.gz``)."""
    top = Path(path).resolve().relative_to(Path(root).resolve()).parts[0]
    if top == "backgrounds":
        return "backgrounds.zip"
    return f"data{top}.tar.gz" if top.isdigit() else "(the archive holding it)"


def _redownload_note(out: Path, bad: list[dict]) -> str:
    """Write ``out/BAD_FILES.txt`` (each bad file, its problem, its archive); the one-line error."""
    archives = sorted({archive_of(b["file"], out) for b in bad})
    lines = [f"{b['file']}: {b['problem']} (in {archive_of(b['file'], out)})" for b in bad]
    note = out / "BAD_FILES.txt"
    atomic_write_text(note, "\n".join(["# bad files after unpacking; re-download: " + " ".join(archives),
                                       *lines]) + "\n")
    return (f"{out}: {len(bad)} bad file(s) after unpacking, listed in {note}; the unpacked files are kept. "
            f"Re-download {', '.join(archives)} and run 'python -m bnsae data fetch' again")
