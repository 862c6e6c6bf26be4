"""On-disk cache keyed by full configuration, safe against crashes and concurrency.

Every cached artefact (features of a dataset, a trained model, an experiment's
result table) is stored under ``cache_dir()/KIND/<hash>.<ext>`` where the hash
covers a JSON description of everything the artefact depends on. Writes go to
a temporary file in the same folder and are ``os.replace``d into place, so an
interrupted run never leaves a half-written entry under the final name; a lock
file (``fcntl.flock``) makes two processes that want the same entry at once
build it once: the second waits and then reads what the first wrote.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

from . import config

CACHE_VERSION = 1

# The code version of each stage whose results are cached. Bump a stage's number when its code
# changes what it computes; every key that names the stage then moves (:func:`make_key`).
CODE_VERSIONS = {
    "features": 5,       # Lenz steps 1-7 (bnsae.features)
    "train": 3,          # Algorithm 1 (bnsae.training)
    "mining": 2,         # the search-trained evaluator (bnsae.mining)
    "detection": 3,      # the detection experiment (bnsae.experiments.detection)
    "calibration": 1,    # a reference root's calibration statistics (bnsae.experiments.calibration)
    "modern": 1,         # GR-ConvNet and GG-CNN trained and evaluated on the folds (bnsae.modern)
}


class CacheError(RuntimeError):
    """A cache entry exists but cannot be read (truncated or foreign), or cannot be written."""


_WRITE_ERRNOS = {errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EPERM, errno.EDQUOT, errno.ENOTDIR}


def write_error(e: OSError, path) -> OSError | CacheError:
    """A disk-full / read-only / no-permission error as one line naming the path; others unchanged."""
    if e.errno not in _WRITE_ERRNOS:
        return e
    where = e.filename or path
    return CacheError(f"{where}: cannot write ({e.strerror or e}); free some space or point "
                      f"{config.HOME_ENV} to a writable folder")


def key_hash(key: Any) -> str:
    """Stable 16-hex-digit hash of a JSON-able key (dicts sorted, tuples as lists)."""
    blob = json.dumps({"v": CACHE_VERSION, "key": key}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def make_key(stages, **parts) -> dict:
    """The cache key of a result: ``parts`` (everything the result depends on besides code, JSON-able)
    and, under ``"code"``, the :data:`CODE_VERSIONS` of each stage in ``stages`` whose code computed it.

    Every cached kind builds its key here, so that bumping a stage's version moves exactly the
    entries that depend on it."""
    stages = (stages,) if isinstance(stages, str) else tuple(stages)
    unknown = [s for s in stages if s not in CODE_VERSIONS]
    if unknown:
        raise KeyError(f"make_key: unknown stage(s) {unknown}; known: {sorted(CODE_VERSIONS)}")
    if "code" in parts:
        raise ValueError("make_key: 'code' is reserved for the stages' code versions")
    return {**parts, "code": {s: CODE_VERSIONS[s] for s in stages}}


def entry_path(kind: str, key: Any, ext: str) -> Path:
    d = config.cache_dir() / kind
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(e, d) from None
    return d / f"{key_hash(key)}.{ext}"


@contextlib.contextmanager
def atomic_path(path: Path, clean_stale: bool = False):
    """Yield a temporary path beside ``path``; on success move it into place.

    ``clean_stale``: first delete this target's temporary files left by a writer that was
    killed mid-write (only where no other writer of ``path`` can be running)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if clean_stale:
            for stale in path.parent.glob(f".{path.name}.*.tmp"):
                stale.unlink(missing_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise write_error(e, path.parent) from None
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as e:
        raise write_error(e, path) from None
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


@contextlib.contextmanager
def file_lock(path: Path):
    """Exclusive inter-process lock on ``path.lock`` for the duration of the block.

    ``flock`` locks belong to the open file, so the kernel releases them when
    the holder dies (even by SIGKILL): a lock file left behind by a dead
    process never blocks anyone. The holder's pid is written into the file
    for humans only.
    """
    lock = Path(str(path) + ".lock")
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
        fh = open(lock, "a+")
    except OSError as e:
        raise write_error(e, lock) from None
    with fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            fh.seek(0)
            fh.truncate()
            fh.write(f"{os.getpid()}\n")
            fh.flush()
        except OSError:
            pass                              # the pid is only a hint (disk full: keep going)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def cached(kind: str, key: Any, ext: str,
           build: Callable[[], Any],
           save: Callable[[Any, Path], None],
           load: Callable[[Path], Any],
           refresh: bool = False) -> Any:
    """Return the entry for ``key``, building and saving it atomically if absent.

    ``save(obj, tmp_path)`` writes the object; ``load(path)`` reads it back. An
    entry that fails to load (truncated by a crash outside this function, or
    written by an incompatible version) is rebuilt, never returned.
    The key itself is stored beside the entry as ``<hash>.key.json`` for humans.
    """
    path = entry_path(kind, key, ext)
    if path.exists() and not refresh:
        try:
            return load(path)
        except Exception:
            pass  # fall through: rebuild under the lock
    with file_lock(path):
        for stale in path.parent.glob(f".{path.name.split('.')[0]}.*.tmp"):
            stale.unlink(missing_ok=True)   # left by a writer killed mid-write (writers hold this lock)
        if path.exists() and not refresh:
            try:
                return load(path)
            except Exception:
                path.unlink()
        obj = build()
        with atomic_path(path) as tmp:
            save(obj, tmp)
        atomic_write_text(path.with_suffix(".key.json"), json.dumps(key, sort_keys=True, indent=1, default=str))
    return load(path)
