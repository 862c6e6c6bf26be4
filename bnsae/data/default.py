"""The default dataset: a real Cornell copy when the user points to one, else
the synthetic twin, generated once and cached under ``data/``.

Resolution order: ``$BNSAE_DATA`` (any Cornell-format root), then
``data/cornell/`` in the checkout, then ``data/synthetic-<N>img-seed<S>/``
written by :mod:`bnsae.data.twin` with the active profile's
:class:`~bnsae.config.SynthConfig` (generated on first use, atomically).
"""
from __future__ import annotations

from pathlib import Path

from .. import config
from ..cache import file_lock
from . import twin


def default_root(prof: config.Profile | None = None, generate: bool = True) -> Path:
    """Path of the dataset every notebook and command uses unless told otherwise."""
    real = config.real_data_root()
    if real is not None:
        return real
    prof = prof or config.profile()
    root = config.synthetic_root(prof)
    if generate and not twin.is_complete(root, prof.synth):   # absent, or another config or twin version
        with file_lock(root):              # parallel notebooks generate it once
            twin.ensure_synthetic(root, prof.synth)
    return root


def describe_source(root: Path) -> str:
    """'real Cornell (path)' or 'synthetic twin (path)' for reports."""
    root = Path(root)
    synthetic = (root / "SYNTH_COMPLETE.json").exists()
    return f"{'synthetic twin' if synthetic else 'Cornell-format data'} at {root}"


def real_sample_root() -> Path | None:
    """A real Cornell copy to compare the synthetic twin with, if one is at hand.

    ``$BNSAE_DATA`` / ``data/cornell`` first, then the 61-image sample that the
    project's CI keeps beside the checkout (``../shared/cornell``); None if
    neither exists.
    """
    real = config.real_data_root()
    if real is not None and real.exists() and not (real / "SYNTH_COMPLETE.json").exists():
        return real
    for base in (config.home(), Path(__file__).resolve().parents[2]):
        sample = base.parent / "shared" / "cornell"
        if (sample / "01").is_dir():
            return sample
    return None
