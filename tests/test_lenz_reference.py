"""The ``lenz`` preset against the output of Lenz's own MATLAB code (run in Octave) on 38
rectangles of the real sample (``cornell/lenz/reference``), pixel for pixel in the same
crop frame, no re-orientation."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import CORNELL

REF = CORNELL / "lenz" / "reference"
LIMITS = {"D": 0.97, "Y": 0.97, "U": 0.97, "V": 0.97, "Nx": 0.9, "Ny": 0.9, "Nz": 0.9}


@pytest.fixture(scope="module")
def table(real_ds):
    path = REF / "lenz_features_matlab_surfnorm.npz"
    if not path.is_file():
        pytest.skip(f"Lenz reference features not found at {path}")
    from bnsae.experiments.presets import reference_correlations
    return reference_correlations(real_ds, path)


def test_lenz_preset_matches_lenz_code_per_channel(table):
    for ch, limit in LIMITS.items():
        assert table["median_r"][ch] >= limit, (ch, table["median_r"][ch])
    assert table["n"] == 38


def test_lenz_preset_masks_agree_with_lenz_code(table):
    assert table["depth_mask_agree"] >= 0.95 and table["colour_mask_agree"] >= 0.95


def test_default_preset_is_further_from_lenz_code(real_ds):
    """The check can fail: the default preset's features (another resize, hole filling
    and processing grid, 0-based pixels) correlate less with Lenz's in colour."""
    path = REF / "lenz_features_matlab_surfnorm.npz"
    if not path.is_file():
        pytest.skip(f"Lenz reference features not found at {path}")
    from bnsae.config import feature_preset
    from bnsae.experiments.presets import reference_correlations
    t = reference_correlations(real_ds, path, feature_preset("default", remove_table_plane=False))
    lenz = reference_correlations(real_ds, path)
    assert t["median_r"]["U"] < lenz["median_r"]["U"] - 0.01


def test_preset_comparison_runs_on_small_sets_and_names_why_it_skips_large_ones(synth_root):
    import dataclasses
    from bnsae import config
    from bnsae.data.cornell import load_dataset
    from bnsae.experiments.presets import presets_skip_reason
    prof = config.profile("ci")
    ds = load_dataset(synth_root)
    assert presets_skip_reason(ds, prof) is None                       # 16 images <= 100
    small_cap = dataclasses.replace(prof, experiment=dataclasses.replace(prof.experiment, presets_max_images=10))
    why = presets_skip_reason(ds, small_cap)
    assert why is not None and "16 images" in why and "presets_max_images = 10" in why
