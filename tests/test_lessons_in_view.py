"""Every lesson builds its equation in view, states its numbers and makes the reader code (issue 43,
items 1, 4 and 5), in cells tagged with the lesson's number ``NN``:

- ``in-view-NN``: a markdown cell, then a code cell of at most :data:`MAX_IN_VIEW_LINES` lines of
  code (comments and blank lines aside) that checks what it computed against the library
  (``torch.testing.assert_close``, ``np.testing.assert_allclose`` / ``assert_array_equal``);
- ``found-NN``: a code cell under the "What we found" heading, before the exercises, that renders the
  run's numbers with ``lesson.what_we_found``;
- ``exercise-NN``: a markdown cell headed "Coding exercise", then at once its worked solution, a code
  cell tagged ``solution`` and ``exercise-NN`` whose source JupyterLab shows collapsed
  (``metadata.jupyter.source_hidden``); nbmake runs it with the lesson, so it stays correct.

A tag with another lesson's number is an error (a cell copied and not retagged). The parameters cell
names the ``lesson`` profile that ``bash scripts/run.sh lab`` starts, the paper's sizes and real data
(item 6). The cells are read, not run; nbmake runs them.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb"))
MAX_IN_VIEW_LINES = 40           # issue 43: "a cell of at most about 40 lines"
CHECK = re.compile(r"torch\.testing\.assert_close|np\.testing\.assert_(?:allclose|array_equal)|"
                   r"numpy\.testing\.assert_(?:allclose|array_equal)")
_TAG = re.compile(r"^(in-view|found|exercise)-(\d\d)$")


def _tags(cell) -> list[str]:
    return list(cell.get("metadata", {}).get("tags", []))


def _src(cell) -> str:
    s = cell.get("source", "")
    return "".join(s) if isinstance(s, list) else s


def _code_lines(src: str) -> int:
    return sum(1 for ln in src.splitlines() if ln.strip() and not ln.strip().startswith("#"))


def _heading(cells, pattern: str) -> int | None:
    return next((i for i, c in enumerate(cells) if c["cell_type"] == "markdown"
                 and re.search(pattern, _src(c), re.M | re.I)), None)


def lesson_problems(cells: list[dict], num: str) -> list[str]:
    """What lesson ``num``'s ``cells`` (nbformat cell dicts) lack of the module doc's rules."""
    bad = []
    for i, c in enumerate(cells):
        for t in _tags(c):
            m = _TAG.match(t)
            if m and m.group(2) != num:
                bad.append(f"cell {i}: tag {t!r} names lesson {m.group(2)}")
    tagged = lambda tag, kind: [i for i, c in enumerate(cells) if tag in _tags(c) and c["cell_type"] == kind]

    code = tagged(f"in-view-{num}", "code")
    if not tagged(f"in-view-{num}", "markdown") or not code:
        bad.append(f"no markdown and code cell tagged in-view-{num}")
    for i in code:
        src = _src(cells[i])
        if not CHECK.search(src):
            bad.append(f"cell {i} (in-view-{num}): no check against the library (assert_close / assert_allclose)")
        if _code_lines(src) > MAX_IN_VIEW_LINES:
            bad.append(f"cell {i} (in-view-{num}): {_code_lines(src)} lines of code (at most {MAX_IN_VIEW_LINES})")

    found = tagged(f"found-{num}", "code")
    lo, hi = _heading(cells, r"^#+\s*What we found"), _heading(cells, r"^#+\s*Exercises")
    if not found:
        bad.append(f"no code cell tagged found-{num}")
    for i in found:
        if "lesson.what_we_found(" not in _src(cells[i]):
            bad.append(f"cell {i} (found-{num}): does not call lesson.what_we_found")
        if lo is None or hi is None or not lo < i < hi:
            bad.append(f"cell {i} (found-{num}): not between the 'What we found' and 'Exercises' headings")

    ex = tagged(f"exercise-{num}", "markdown")
    if not ex:
        bad.append(f"no markdown cell tagged exercise-{num}")
    for i in ex:
        if not re.search(r"^#+\s*Coding exercise", _src(cells[i]), re.M):
            bad.append(f"cell {i} (exercise-{num}): no 'Coding exercise' heading")
        nxt = cells[i + 1] if i + 1 < len(cells) else None
        if nxt is None or nxt["cell_type"] != "code" or not {"solution", f"exercise-{num}"} <= set(_tags(nxt)):
            bad.append(f"cell {i} (exercise-{num}): not followed by a code cell tagged solution and exercise-{num}")
        elif not nxt.get("metadata", {}).get("jupyter", {}).get("source_hidden"):
            bad.append(f"cell {i + 1} (solution): not collapsed (metadata.jupyter.source_hidden)")
        elif not _src(nxt).strip():
            bad.append(f"cell {i + 1} (solution): empty")
    return bad


# --------------------------------------------------------------------------- the rules on constructed cells
def _md(text, *tags):
    return {"cell_type": "markdown", "source": text, "metadata": {"tags": list(tags)}}


def _code(text, *tags, hidden=False):
    meta = {"tags": list(tags)}
    if hidden:
        meta["jupyter"] = {"source_hidden": True}
    return {"cell_type": "code", "source": text, "metadata": meta}


def _good(num="05"):
    return [_md("# Title"), _md("## In view", f"in-view-{num}"),
            _code("y = f(x)\ntorch.testing.assert_close(y, lib(x))", f"in-view-{num}"),
            _md("## What we found"), _code("lesson.what_we_found(rows, 'meaning')", f"found-{num}"),
            _md("## Exercises\n\n1. one\n2. two"), _md("### Coding exercise\n\nWrite it.", f"exercise-{num}"),
            _code("solve()", "solution", f"exercise-{num}", hidden=True)]


def test_a_complete_lesson_passes():
    assert lesson_problems(_good(), "05") == []


def test_each_missing_piece_is_named():
    cells = _good()
    cells[2] = _code("y = f(x)\nprint(y)", "in-view-05")
    assert lesson_problems(cells, "05") == ["cell 2 (in-view-05): no check against the library "
                                            "(assert_close / assert_allclose)"]
    cells = _good()
    cells[2] = _code("\n".join(["x = 1"] * 41) + "\nnp.testing.assert_allclose(x, 1)", "in-view-05")
    assert lesson_problems(cells, "05") == ["cell 2 (in-view-05): 42 lines of code (at most 40)"]
    cells = _good()
    cells[7] = _code("solve()", "solution", "exercise-05")                 # shown, not collapsed
    assert lesson_problems(cells, "05") == ["cell 7 (solution): not collapsed (metadata.jupyter.source_hidden)"]
    cells = _good()
    cells[4], cells[5] = cells[5], cells[4]                                 # the found cell after the exercises
    assert lesson_problems(cells, "05") == ["cell 5 (found-05): not between the 'What we found' and "
                                            "'Exercises' headings"]
    assert lesson_problems(_good("07"), "08")[0] == "cell 1: tag 'in-view-07' names lesson 07"
    assert len(lesson_problems(_good()[:1], "05")) == 3                     # nothing tagged at all


# --------------------------------------------------------------------------- the repository's lessons
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name[:2] for p in NOTEBOOKS])
def test_lesson_has_its_in_view_found_and_coding_exercise_cells(path):
    cells = json.loads(path.read_text())["cells"]
    bad = lesson_problems(cells, path.name[:2])
    assert not bad, f"{path.name}:\n  " + "\n  ".join(bad)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name[:2] for p in NOTEBOOKS])
def test_parameters_cell_says_how_to_switch_to_paper_sizes_and_real_data(path):
    """Issue 43, item 6: the lesson profile is the default under ``run.sh lab``; the parameters cell
    names it, the paper's sizes and where real data go."""
    cell = next(c for c in json.loads(path.read_text())["cells"] if "parameters" in _tags(c))
    lines = {ln.split("=", 1)[0].strip(): ln for ln in _src(cell).splitlines() if "=" in ln and "#" in ln}
    assert '"lesson"' in lines.get("PROFILE", "") and "paper's sizes" in lines.get("PROFILE", ""), \
        f"{path.name}: the PROFILE line does not name the lesson profile and the paper's sizes"
    assert "real Cornell data" in lines.get("DATA", ""), f"{path.name}: the DATA line does not say how to use real data"
