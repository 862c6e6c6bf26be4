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


def _dead_pid() -> int:
    p = mp.get_context("fork").Process(target=os._exit, args=(0,))
    p.start()
    p.join()
    return p.pid


def test_stale_lock_of_a_dead_process_does_not_block(tmp_path, monkeypatch):
    """A lock file left behind by a dead process (its pid inside) is taken at once."""
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))
    path = cache.entry_path("t", "stale", "npy")
    lock = path.with_name(path.name + ".lock")
    lock.write_text(f"{_dead_pid()}\n")
    q = mp.get_context("fork").Queue()
    p = mp.get_context("fork").Process(target=lambda: q.put(int(cache.cached(
        "t", "stale", "npy", lambda: np.arange(4), _save, _load).sum())))
    p.start()
    p.join(20)
    alive = p.is_alive()
    if alive:
        p.kill()
    assert not alive and q.get(timeout=5) == 6
    assert lock.read_text().strip() == str(p.pid)            # the new holder wrote its pid


def _hold_lock(home, started):
    os.environ["BNSAE_HOME"] = home
    with cache.file_lock(cache.entry_path("t", "held", "npy")):
        started.set()
        time.sleep(600)


def test_lock_of_a_killed_holder_is_released(tmp_path, monkeypatch):
    """SIGKILL while holding the lock (a run killed mid-build): the next builder is not blocked."""
    import signal
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))
    ctx = mp.get_context("fork")
    started = ctx.Event()
    holder = ctx.Process(target=_hold_lock, args=(str(tmp_path), started))
    holder.start()
    assert started.wait(20)
    os.kill(holder.pid, signal.SIGKILL)
    holder.join(10)
    t0 = time.perf_counter()
    out = cache.cached("t", "held", "npy", lambda: np.arange(3), _save, _load)
    assert np.array_equal(out, np.arange(3)) and time.perf_counter() - t0 < 10


def test_disk_full_gives_one_line_and_no_partial_entry(tmp_path, monkeypatch):
    import errno

    import pytest
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))

    def full(obj, tmp):
        with open(tmp, "wb") as fh:
            fh.write(b"x" * 1000)                           # part of the entry got out
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp))
    with pytest.raises(cache.CacheError, match="No space left on device.*BNSAE_HOME") as e:
        cache.cached("t", "full", "npy", lambda: np.arange(10), full, _load)
    assert "\n" not in str(e.value) and str(tmp_path) in str(e.value)
    d = cache.entry_path("t", "full", "npy").parent
    assert sorted(p.name for p in d.iterdir() if not p.name.endswith(".lock")) == []


def test_read_only_home_gives_one_line(tmp_path, monkeypatch, capsys, synth_root):
    """A read-only BNSAE_HOME: the command says which path and why, in one line, exit 2."""
    import errno
    import tempfile

    from bnsae.cli import main

    def read_only(*a, dir=None, **k):
        raise OSError(errno.EROFS, "Read-only file system", str(dir))
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path / "home"))
    monkeypatch.setattr(tempfile, "mkstemp", read_only)
    r = cache.entry_path("t", "ro", "npy")
    try:
        cache.cached("t", "ro", "npy", lambda: np.arange(2), _save, _load)
    except cache.CacheError as e:
        assert str(r.parent) in str(e) and "Read-only file system" in str(e)
    else:
        raise AssertionError("no error on a read-only home")
    assert [p.name for p in r.parent.iterdir() if not p.name.endswith(".lock")] == []
    code = main(["--quiet", "features", str(synth_root), "--out", str(tmp_path / "f.npz")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"error: {tmp_path / 'home' / 'data' / 'cache' / 'features'}: cannot write "
                          "(Read-only file system)")
    assert not (tmp_path / "f.npz").exists()


def test_recognition_key_ignores_detection_settings_only():
    import dataclasses
    from bnsae import config
    p = config.profile("ci")
    k = config.recognition_key(p)
    tuned = dataclasses.replace(
        p, search=dataclasses.replace(p.search, rerank_top=7),
        mining=dataclasses.replace(p.mining, rounds=3),
        experiment=dataclasses.replace(p.experiment, detection_images_per_fold=99, detector="paper"))
    assert config.recognition_key(tuned) == k
    assert cache.key_hash(config.recognition_key(tuned)) == cache.key_hash(k)
    trained = dataclasses.replace(p, train=dataclasses.replace(p.train, adam_epochs=p.train.adam_epochs + 1))
    assert config.recognition_key(trained) != k
    seeds = dataclasses.replace(p, experiment=dataclasses.replace(p.experiment, seeds=(0, 1)))
    assert config.recognition_key(seeds) != k
    assert "search" in config.as_dict(p) and "search" not in k
