"""benchmarks/versions.py: two checkouts in one process, timed alternately (the before/after ratios)."""
import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def versions():
    spec = importlib.util.spec_from_file_location("bench_versions", REPO / "benchmarks" / "versions.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_load_other_gives_separate_modules_and_leaves_ours(versions):
    import bnsae.rectangles as ours
    before = {k: v for k, v in sys.modules.items() if k == "bnsae" or k.startswith("bnsae.")}
    o = versions.load_other(REPO, "rectangles", "data.cornell")
    assert o.rectangles is not ours and Path(o.rectangles.__file__).resolve() == Path(ours.__file__).resolve()
    assert o.rectangles.__name__ == f"{o.package}.rectangles" != ours.__name__
    assert o.data_cornell.rect_params is o.rectangles.rect_params       # its imports resolve within it
    assert {k: v for k, v in sys.modules.items() if k == "bnsae" or k.startswith("bnsae.")} == before


def test_load_other_names_a_folder_that_is_no_checkout(versions, tmp_path):
    with pytest.raises(FileNotFoundError, match="not a bnsae checkout"):
        versions.load_other(tmp_path, "config")


def test_alternate_swaps_the_order_every_round(versions):
    order, ticks = [], iter(range(1000))
    this = lambda: order.append("this")             # noqa: E731
    other = lambda: order.append("other")           # noqa: E731
    r = versions.alternate(this, other, repeats=4, clock=lambda: next(ticks), warmup=True)
    assert order == ["this", "other"] + ["this", "other", "other", "this"] * 2
    assert len(r["this_seconds"]) == len(r["other_seconds"]) == 4 and r["ratio"] == 1.0


def test_alternate_ratio_is_other_over_this(versions):
    now = [0.0]
    this = lambda: now.__setitem__(0, now[0] + 1.0)      # noqa: E731  (a call of 1 s)
    other = lambda: now.__setitem__(0, now[0] + 3.0)     # noqa: E731  (a call of 3 s)
    r = versions.alternate(this, other, repeats=5, clock=lambda: now[0], warmup=False)
    assert r["this_seconds"] == [1.0] * 5 and r["other_seconds"] == [3.0] * 5 and r["ratio"] == 3.0


def test_ratio_interval_of_paired_rounds(versions):
    """The paired ratio is the geometric mean of other/this per round, with a bootstrap interval over
    rounds: exact for a constant ratio, holding 1 for a checkout against itself under noise."""
    geo, lo, hi = versions.ratio_interval([1.0, 2.0, 4.0], [3.0, 6.0, 12.0])
    assert geo == pytest.approx(3.0) and lo == pytest.approx(3.0) and hi == pytest.approx(3.0)
    geo, lo, hi = versions.ratio_interval([1.0, 2.0, 1.0, 2.0], [2.0, 1.0, 2.0, 1.0])
    assert geo == pytest.approx(1.0) and lo < 1.0 < hi
    assert lo == pytest.approx(0.5) and hi == pytest.approx(2.0)     # every resample of 4 pairs lies in [1/2, 2]
    with pytest.raises(ValueError, match="no pair"):
        versions.ratio_interval([], [])


def test_alternate_reports_the_paired_interval(versions):
    now = [0.0]
    this = lambda: now.__setitem__(0, now[0] + 1.0)      # noqa: E731
    other = lambda: now.__setitem__(0, now[0] + 2.0)     # noqa: E731
    r = versions.alternate(this, other, repeats=3, clock=lambda: now[0], warmup=False)
    assert r["geomean_ratio"] == pytest.approx(2.0) and r["ratio_low"] == pytest.approx(2.0) == r["ratio_high"]
