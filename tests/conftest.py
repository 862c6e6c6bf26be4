"""Shared fixtures: the real Cornell sample, an isolated BNSAE_HOME, a small synthetic set."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("BNSAE_SHARED", REPO.parent / "shared"))
CORNELL = SHARED / "cornell"


@pytest.fixture(scope="session", autouse=True)
def _isolated_home(tmp_path_factory):
    """Caches and generated data go to a temporary home, never into the checkout."""
    old = {k: os.environ.get(k) for k in ("BNSAE_HOME", "BNSAE_DATA", "BNSAE_PROFILE")}
    os.environ["BNSAE_HOME"] = str(tmp_path_factory.mktemp("bnsae-home"))
    os.environ.pop("BNSAE_DATA", None)
    os.environ["BNSAE_PROFILE"] = "ci"
    yield
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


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
    from bnsae.data.synth import write_synthetic_dataset
    out = tmp_path_factory.mktemp("synth") / "cornell"
    write_synthetic_dataset(out, images=16, seed=3, pointclouds=2, backgrounds=3, progress=False)
    return out
