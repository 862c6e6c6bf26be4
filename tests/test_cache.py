"""The on-disk cache: atomic writes, truncated entries, concurrent builders."""
import multiprocessing as mp
import os
import time

import numpy as np

from bnsae import cache


def _save(obj, tmp):
    with open(tmp, "wb") as fh:
        np.save(fh, obj)


def _load(path):
    return np.load(path)


def test_key_hash_stable_and_sensitive():
    assert cache.key_hash({"a": 1, "b": [1, 2]}) == cache.key_hash({"b": (1, 2), "a": 1})
    assert cache.key_hash({"a": 1}) != cache.key_hash({"a": 2})


def test_cached_builds_once(tmp_path, monkeypatch):
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))
    calls = []
    build = lambda: calls.append(1) or np.arange(5)
    a = cache.cached("t", {"k": 1}, "npy", build, _save, _load)
    b = cache.cached("t", {"k": 1}, "npy", build, _save, _load)
    assert calls == [1] and np.array_equal(a, b)
    assert not list((tmp_path / "data" / "cache" / "t").glob("*.tmp"))


def test_truncated_entry_is_rebuilt(tmp_path, monkeypatch):
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))
    cache.cached("t", "k", "npy", lambda: np.arange(1000), _save, _load)
    path = cache.entry_path("t", "k", "npy")
    path.write_bytes(path.read_bytes()[:100])            # as if a run died mid-write
    out = cache.cached("t", "k", "npy", lambda: np.arange(1000), _save, _load)
    assert np.array_equal(out, np.arange(1000))


def test_failed_build_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))

    def boom():
        raise RuntimeError("interrupted")
    try:
        cache.cached("t", "x", "npy", boom, _save, _load)
    except RuntimeError:
        pass
    assert not cache.entry_path("t", "x", "npy").exists()
    assert not [p for p in cache.entry_path("t", "x", "npy").parent.iterdir() if p.suffix in (".npy", ".tmp")]


def _worker(home, q):
    os.environ["BNSAE_HOME"] = home

    def build():
        time.sleep(0.5)
        with open(os.path.join(home, "builds.log"), "a") as fh:
            fh.write("x")
        return np.arange(10)
    q.put(cache.cached("t", "shared", "npy", build, _save, _load).sum())


def test_two_processes_build_one_entry(tmp_path):
    q = mp.get_context("fork").Queue()
    ps = [mp.get_context("fork").Process(target=_worker, args=(str(tmp_path), q)) for _ in range(2)]
    for p in ps:
        p.start()
    for p in ps:
        p.join(30)
    assert [q.get(timeout=5), q.get(timeout=5)] == [45, 45]
    assert (tmp_path / "builds.log").read_text() == "x"      # built once
    entries = list((tmp_path / "data" / "cache" / "t").glob("*.npy"))
    assert len(entries) == 1
