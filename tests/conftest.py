"""Shared fixtures: the real Cornell sample, an isolated BNSAE_HOME, a small synthetic set."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("BNSAE_SHARED", REPO.parent / "shared"))
CORNELL = SHARED / "cornell"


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
