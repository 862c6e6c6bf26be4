"""Two checkouts of bnsae in one process, timed call by call: the before/after ratio of a change.

On a shared machine the load drifts between separate runs by tens of per cent, so a speed claim
compares the code before and after a change *in one run*: :func:`load_other` imports another
checkout's ``bnsae`` modules under a package name of their own beside this checkout's, and
:func:`alternate` times a pair of calls alternately, swapping their order every round, so that a
drifting load hits both alike. The ratio is ``other / this`` of the median seconds per call: above
1, this checkout is faster. Its noise is given by :func:`ratio_interval`: each round's two calls
run back to back, so their ratio is one paired measurement, and a bootstrap over rounds of the
geometric mean of those ratios gives a 95% interval (a checkout compared with itself on a loaded
2-core machine gave medians 8% apart with 6 rounds each; the interval is what says whether a
ratio is a change or noise). ``features.py``, ``train.py`` and ``detect.py`` take
``--compare-with ROOT`` (e.g. ``git worktree add --detach /tmp/before COMMIT``).
"""
from __future__ import annotations

import importlib
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np


def load_other(root: Path, *names: str) -> SimpleNamespace:
    """The modules ``bnsae.<name>`` of the checkout at ``root`` (e.g. ``"features"``, ``"config"``),
    as attributes of the returned namespace (``"data.cornell"`` -> ``data_cornell``).

    The other checkout's package is imported under its own name (a link ``bnsae_other_<n>`` to
    ``root/bnsae`` in a temporary folder), so that its relative imports, function-local ones
    included, resolve to its own modules at call time; this checkout's ``bnsae`` is untouched."""
    root = Path(root).resolve()
    if not (root / "bnsae" / "__init__.py").is_file():
        raise FileNotFoundError(f"{root}: not a bnsae checkout (no bnsae/__init__.py)")
    name = f"bnsae_other_{len(_LINKS)}"
    folder = Path(tempfile.mkdtemp(prefix="bnsae-versions-"))
    (folder / name).symlink_to(root / "bnsae", target_is_directory=True)
    _LINKS.append(folder)
    sys.path.insert(0, str(folder))
    try:
        mods = {n.replace(".", "_"): importlib.import_module(f"{name}.{n}") for n in names}
    finally:
        sys.path.remove(str(folder))
    return SimpleNamespace(root=root, package=name, **mods)


_LINKS: list = []           # the temporary folders of load_other (its packages keep importing from them)


def ratio_interval(this_seconds, other_seconds, level: float = 0.95, n_boot: int = 4000, seed: int = 0):
    """``(geometric mean, low, high)`` of the paired ratios ``other / this``: the mean of their logs
    and its bootstrap interval over the pairs at ``level`` (seeded), back on the ratio scale."""
    r = np.log(np.asarray(other_seconds, dtype=float) / np.asarray(this_seconds, dtype=float))
    if r.size == 0:
        raise ValueError("ratio_interval: no pair of timings")
    boots = np.random.default_rng(seed).choice(r, (n_boot, r.size)).mean(1)
    lo, hi = np.quantile(boots, [(1 - level) / 2, (1 + level) / 2])
    return float(np.exp(r.mean())), float(np.exp(lo)), float(np.exp(hi))


def alternate(this, other, repeats: int, clock=time.perf_counter, warmup: bool = True) -> dict:
    """Time ``this()`` and ``other()`` ``repeats`` times each, alternately (order swapped every
    round). Returns the seconds of every call, their medians, ``ratio = median other / median this``
    and :func:`ratio_interval` of the rounds' pairs (``geomean_ratio``, ``ratio_low``, ``ratio_high``)."""
    t_this, t_other = [], []
    if warmup:
        this(), other()
    for i in range(repeats):
        pair = [(this, t_this), (other, t_other)]
        for call, ts in (pair if i % 2 == 0 else pair[::-1]):
            t = clock()
            call()
            ts.append(clock() - t)
    m_this, m_other = float(np.median(t_this)), float(np.median(t_other))
    geo, lo, hi = ratio_interval(t_this, t_other)
    return {"this_seconds": t_this, "other_seconds": t_other, "this_median": m_this, "other_median": m_other,
            "ratio": m_other / m_this, "geomean_ratio": geo, "ratio_low": lo, "ratio_high": hi}
