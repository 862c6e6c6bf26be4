"""Shared fixtures: the real Cornell sample, an isolated BNSAE_HOME, a small synthetic set."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("BNSAE_SHARED", REPO.parent / "shared"))
CORNELL = SHARED / "cornell"


# The longest items of `scripts/run.sh test` (pytest --durations: about 300 s for each whole-suite
# reproduce, 170 s for notebook 09 at a 169 GFLOP/s peak), run first and in this order. With
# `--maxschedchunk=1` the two workers start on two items each (the first and second, the third and
# fourth), so the two reproduce runs go to different workers and the rest fills in behind them.
LONGEST_FIRST = ("test_reproduce_on_a_tiff_only_root_killed_and_rerun", "09_detection.ipynb",
                 "test_reproduce_on_a_clouds_only_root_without_backgrounds", "01_data_exploration.ipynb",
                 "02_features.ipynb", "04_bn_mask.ipynb")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda it: rank.get(it.name, len(rank)))


@pytest.fixture(scope="session")
def _test_home(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("bnsae-home")


@pytest.fixture(autouse=True)
def _isolated_home(_test_home, monkeypatch):
    """Caches and generated data of unit tests go to a temporary home, never into the
    checkout, with the CI profile. (Function-scoped through monkeypatch, so nothing
    leaks into the notebooks that the same pytest session runs under nbmake.)"""
    monkeypatch.setenv("BNSAE_HOME", str(_test_home))
    monkeypatch.delenv("BNSAE_DATA", raising=False)
    monkeypatch.setenv("BNSAE_PROFILE", "ci")


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny tensors: one torch thread avoids oversubscription stalls on a loaded machine."""
    import torch
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def real_root() -> Path:
    if not (CORNELL / "01").is_dir():
        pytest.skip(f"real Cornell sample not found at {CORNELL} (set BNSAE_SHARED)")
    return CORNELL


@pytest.fixture(scope="session")
def real_ds(real_root):
    from bnsae.data.cornell import load_dataset
    return load_dataset(real_root)


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """A small synthetic Cornell-format dataset (16 images, 2 point clouds)."""
    from bnsae.data.twin import write_synthetic_dataset
    out = tmp_path_factory.mktemp("synth") / "cornell"
    write_synthetic_dataset(out, images=16, seed=3, pointclouds=2, backgrounds=3, progress=False)
    return out
