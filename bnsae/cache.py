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
import fcntl
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

from . import config

CACHE_VERSION = 1


class CacheError(RuntimeError):
    """A cache entry exists but cannot be read (truncated or foreign)."""


def key_hash(key: Any) -> str:
    """Stable 16-hex-digit hash of a JSON-able key (dicts sorted, tuples as lists)."""
    blob = json.dumps({"v": CACHE_VERSION, "key": key}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def entry_path(kind: str, key: Any, ext: str) -> Path:
    d = config.cache_dir() / kind
    d.mkdir(parents=True, exist_ok=True)
    return d / f"{key_hash(key)}.{ext}"


@contextlib.contextmanager
def atomic_path(path: Path):
    """Yield a temporary path beside ``path``; on success move it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


@contextlib.contextmanager
def file_lock(path: Path):
    """Exclusive inter-process lock on ``path.lock`` for the duration of the block."""
    lock = Path(str(path) + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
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
