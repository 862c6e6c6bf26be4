"""The notebooks' shared set-up: load the study a lesson works on and say what it is.

Notebooks 02-08 open with the same step: the profile, the dataset and its features
(:func:`bnsae.experiments.recognition.load_study`), and two printed lines naming the data and
counting its rectangles. :func:`setup` is that step, so a lesson's set-up cell reads::

    prof = config.profile(PROFILE)
    study = lesson.setup(prof, DATA)
"""
from __future__ import annotations

from . import config
from .data.default import describe_source
from .experiments.recognition import Study, load_study


def setup(profile: str | config.Profile | None = None, data=None, progress: bool = True) -> Study:
    """Load ``data`` (a Cornell-format root; None: the default dataset) and its features under
    ``profile`` (a name, a :class:`bnsae.config.Profile`, or None for the active profile), print
    where the data come from and how many rectangles have features, and return the
    :class:`~bnsae.experiments.recognition.Study` (its profile is ``study.prof``)."""
    prof = config.profile(profile)
    study = load_study(data, prof, progress=progress)
    print(f"profile {prof.name}; data: {describe_source(study.root)}")
    print(f"{len(study.y)} rectangles with features ({study.y.sum()} positive), "
          f"{study.features.skipped} images without depth skipped")
    return study
