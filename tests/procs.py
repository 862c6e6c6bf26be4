"""Helpers for tests that run `python -m bnsae` as a real subprocess and stop it."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _as_from_a_terminal():
    # A shell starts background jobs with SIGINT ignored, and a child inherits that (then Python
    # installs no KeyboardInterrupt handler): give the run the default disposition it has when
    # started from a terminal, however the test suite itself was launched.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start(args, home: Path, log: Path, **env):
    e = dict(os.environ, BNSAE_HOME=str(home), BNSAE_PROFILE="ci", **env)
    e.pop("BNSAE_DATA", None)
    fh = open(log, "w")
    p = subprocess.Popen([sys.executable, "-m", "bnsae", *args], stdout=fh, stderr=subprocess.STDOUT, env=e,
                         start_new_session=True,      # its own group: a kill reaches it, not pytest
                         preexec_fn=_as_from_a_terminal)
    p.log = fh
    return p


def wait_for(p, cond, timeout=300):
    t0 = time.monotonic()
    while not cond():
        if p.poll() is not None:
            pytest.fail(f"the run ended (status {p.returncode}) before the kill point")
        if time.monotonic() - t0 > timeout:
            kill(p)
            pytest.fail("the kill point never came")
        time.sleep(0.05)


def kill(p, sig=signal.SIGKILL):
    os.killpg(p.pid, sig)
    p.wait(60)
    p.log.close()
    return p.returncode


def finish(p, timeout=900):
    try:
        p.wait(timeout)
    finally:
        p.log.close()
    return p.returncode
