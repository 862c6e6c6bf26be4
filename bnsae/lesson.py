"""The notebooks' shared steps: load the study a lesson works on, and state what it found.

Notebooks 02-08 open with the same step: the profile, the dataset and its features
(:func:`bnsae.experiments.recognition.load_study`), and two printed lines naming the data and
counting its rectangles. :func:`setup` is that step, so a lesson's set-up cell reads::

    prof = config.profile(PROFILE)
    study = lesson.setup(prof, DATA)

A lesson's "What we found" (issue 43, item 4) states this run's numbers beside the paper's and says
in one sentence what they mean: :func:`what_we_found` renders such rows as a Markdown table with
:class:`IPython.display.Markdown`, the numbers formatted from the run, never typed in::

    lesson.what_we_found([{"quantity": "test accuracy (%)", "ours": 100 * acc, "paper": 95.51,
                           "verdict": word}], "the gap lies inside the bootstrap interval ...")
"""
from __future__ import annotations

import math
from numbers import Real

from IPython.display import Markdown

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


FOUND_COLUMNS = ("quantity", "ours", "paper", "verdict")


def _cell(value, digits: int) -> str:
    """A table cell: a real number with ``digits`` decimals (nan and None read "-"), else its text."""
    if value is None or (isinstance(value, Real) and not isinstance(value, bool) and math.isnan(value)):
        return "-"
    if isinstance(value, Real) and not isinstance(value, bool):
        return f"{value:.{digits}f}"
    return str(value).replace("|", "\\|").replace("\n", " ")


def found_table(rows, digits: int = 2) -> str:
    """The Markdown table of "What we found": one row per dict with the keys of
    :data:`FOUND_COLUMNS` ("paper" and "verdict" may be left out: "-"); ``ValueError`` for a row
    without "quantity" or "ours"."""
    rows = list(rows)
    if not rows:
        raise ValueError("what_we_found: no rows to show")
    lines = ["| " + " | ".join(FOUND_COLUMNS) + " |", "|" + "---|" * len(FOUND_COLUMNS)]
    for k, r in enumerate(rows):
        missing = [c for c in ("quantity", "ours") if c not in r]
        if missing:
            raise ValueError(f"what_we_found: row {k} has no {' or '.join(missing)}: {r!r}")
        lines.append("| " + " | ".join(_cell(r.get(c), digits) for c in FOUND_COLUMNS) + " |")
    return "\n".join(lines)


def what_we_found(rows, meaning: str, digits: int = 2) -> Markdown:
    """This run's numbers beside the paper's (:func:`found_table`) and, under the table, the one
    sentence ``meaning`` that says what they mean; a notebook shows the returned object."""
    if not str(meaning).strip():
        raise ValueError("what_we_found: say in one sentence what the numbers mean")
    return Markdown(found_table(rows, digits) + "\n\n" + str(meaning).strip())
