"""The colours a lesson's text names are the colours :mod:`bnsae.figures` draws (issue 43, item 3: notebook
02 said a green border marks a positive input while ``figures`` draws positives blue).

Read from the lessons' markdown, in the three forms the lessons use:

- ``<colour> border = positive`` and ``positive tiles (<colour> border)``;
- ``positives <colour>``, ``positive (<colour>)`` (the role, then at once its colour);
- ``SAE + BN-SAE (<colour>)``, ``the two-layer SAE (<colour>)``.

Each is checked against :data:`bnsae.figures.COLORS` for the role, named by :data:`NAMES`, the names
:data:`bnsae.figures.PALETTE`'s docstring gives seaborn's colour-blind palette. The paper's own colours
("the paper draws them red and yellow") do not take those forms and are not read.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from bnsae import figures

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb"))
# bnsae.figures.PALETTE, in order (its docstring); "purple" is how the lessons say "reddish purple"
NAMES = ("blue", "orange", "green", "vermillion", "purple", "tan", "pink", "grey", "yellow", "sky blue")
_COLOUR = r"(blue|orange|green|vermillion|red|purple|magenta|tan|pink|grey|gray|yellow|sky blue|black|white)"
_ROLE = {"positive": "pos", "negative": "neg", "sae + bn-sae": "sae+bnsae", "sae+bn-sae": "sae+bnsae",
         "two-layer sae": "sae-reg"}
_FORMS = (re.compile(_COLOUR + r" border\s*=\s*(positive|negative)", re.I),
          re.compile(r"(positive|negative)s?(?: tiles| ones| rectangles)?\s*\(" + _COLOUR + r" border\)", re.I),
          re.compile(r"\b(positive|negative)s?\s+\(?" + _COLOUR + r"\b\)?", re.I),
          re.compile(r"(SAE ?\+ ?BN-SAE|two-layer SAE)(?:'s)?\s*\(" + _COLOUR + r"\)", re.I))


def colour_name(role: str) -> str:
    """The name of the colour ``figures`` draws ``role`` (a key of :data:`bnsae.figures.COLORS`) in."""
    return NAMES[[c.lower() for c in figures.PALETTE].index(figures.COLORS[role].lower())]


def colour_claims(text: str) -> list[tuple[str, str, str]]:
    """``(role key, colour named, the matched text)`` for every colour ``text`` names for a role."""
    out = []
    for k, form in enumerate(_FORMS):
        for m in form.finditer(text):
            colour, role = (m.group(1), m.group(2)) if k == 0 else (m.group(2), m.group(1))
            out.append((_ROLE[re.sub(r"\s+", " ", role.lower())], colour.lower(), m.group(0)))
    return out


def test_colour_claims_by_hand():
    assert colour_claims("## A grid (blue border = positive)") == [("pos", "blue", "blue border = positive")]
    assert [c[:2] for c in colour_claims("the positive tiles (blue border) and the negative ones (orange border)")] \
        == [("pos", "blue"), ("neg", "orange")]
    assert [c[:2] for c in colour_claims("positives blue, negatives orange (the paper draws them red and yellow)")] \
        == [("pos", "blue"), ("neg", "orange")]
    assert [c[:2] for c in colour_claims("the top-1 of SAE + BN-SAE (green) against the two-layer SAE's (purple)")] \
        == [("sae+bnsae", "green"), ("sae-reg", "purple")]
    assert colour_claims("blue negative, red positive, white zero; the paper's magenta") == []


def test_the_old_contradiction_is_caught():
    """Notebook 02's heading before issue 43: the figures draw positives blue."""
    (role, said, _), = colour_claims("## A grid of inputs (depth and Y channels; green border = positive)")
    assert colour_name(role) == "blue" != said


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name[:2] for p in NOTEBOOKS])
def test_lesson_names_the_colours_the_figures_draw(path):
    md = "\n".join("".join(c["source"]) for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "markdown")
    wrong = [f"{text!r}: figures draw {role} in {colour_name(role)}"
             for role, said, text in colour_claims(md) if said != colour_name(role)]
    assert not wrong, f"{path.name}:\n  " + "\n  ".join(wrong)
