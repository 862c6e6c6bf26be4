"""Stopped and restarted: real subprocesses killed (SIGKILL) at a few points and run again give the
same outputs as an uninterrupted run; Ctrl-C prints one line and exits 130."""
from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from procs import finish as _finish, kill as _kill, start as _start, wait_for as _wait_for


def _features(root, out):
    return ["features", str(root), "--out", str(out)]


def _npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _cache_entries(home, kind="features"):
    d = home / "data" / "cache" / kind
    return sorted(d.glob("*.npz")) if d.is_dir() else []


@pytest.fixture(scope="module")
def reference(synth_root, tmp_path_factory):
    """``features`` on the small synthetic root, uninterrupted."""
    tmp = tmp_path_factory.mktemp("ref")
    p = _start(_features(synth_root, tmp / "f.npz"), tmp / "home", tmp / "log")
    assert _finish(p) == 0, (tmp / "log").read_text()
    return _npz(tmp / "f.npz")


KILL_POINTS = {
    "while computing": lambda home, log: "features:" in log.read_text(errors="replace"),
    "after the cache entry, before the output": lambda home, log: bool(_cache_entries(home)),
}


@pytest.mark.parametrize("point", KILL_POINTS)
def test_features_killed_and_rerun_gives_the_same_bytes(tmp_path, synth_root, reference, point):
    home, out, log = tmp_path / "home", tmp_path / "f.npz", tmp_path / "log"
    p = _start(_features(synth_root, out), home, log)
    _wait_for(p, lambda: KILL_POINTS[point](home, log))
    assert _kill(p) == -signal.SIGKILL
    for entry in _cache_entries(home):                  # whatever is under a final name is complete
        assert len(_npz(entry)["x"]) == len(reference["y"])
    assert not out.exists() or _npz(out)["X"].shape == reference["X"].shape
    p = _start(_features(synth_root, out), home, log)
    assert _finish(p) == 0, log.read_text()
    again = _npz(out)
    assert again.keys() == reference.keys()
    for k in reference:
        assert again[k].dtype == reference[k].dtype and again[k].tobytes() == reference[k].tobytes(), k
    assert not list((home / "data" / "cache" / "features").glob(".*.tmp"))      # stale temp files cleaned
    assert not list(tmp_path.glob(".f.npz.*.tmp"))


def test_ctrl_c_is_one_line_and_status_130(tmp_path, synth_root):
    home, log = tmp_path / "home", tmp_path / "log"
    p = _start(_features(synth_root, tmp_path / "f.npz"), home, log)
    _wait_for(p, lambda: "features:" in log.read_text(errors="replace"))
    os.kill(p.pid, signal.SIGINT)
    assert _finish(p, 120) == 130
    text = log.read_text(errors="replace")
    assert "Traceback" not in text
    said = [ln for ln in text.replace("\r", "\n").splitlines() if "interrupted" in ln]
    assert len(said) == 1 and said[0].endswith("interrupted; run the same command again to resume from the cache")
    assert not (tmp_path / "f.npz").exists() and not _cache_entries(home)
