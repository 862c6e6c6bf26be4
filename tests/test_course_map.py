"""The course map names the lesson that computes each of the paper's tables and figures (issue 43,
item 3): ``notebooks/README.md``'s column "the paper" must agree with what each lesson saves.

A lesson saves the paper's Table N as ``artifacts.save_table(.., "table<N>_..")`` and Fig. N as
``artifacts.save_figure(.., "fig<N>_..")`` (N in digits; the name may be an f-string that starts so).
The save calls are read from the lessons' code cells with :mod:`ast`, not by running them. Checked:

- every table or figure a row of the map names is saved by that row's lesson, save the paper's
  diagrams (:data:`DIAGRAMS`: Figs. 1, 2 and 4 draw the task and the networks; nothing computes them);
- every paper table or figure a lesson saves is named in its row, so no lesson computes a result the
  map places elsewhere ("Table IV and Fig. 9 in 08 while 09 computes them");
- no table or figure is named in two rows.
"""
from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MAP = REPO / "notebooks" / "README.md"
NOTEBOOKS = {p.name[:2]: p for p in sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb"))}
DIAGRAMS = {"fig1", "fig2", "fig4"}    # the paper's Fig. 1 (the task), 2 (BN-SAE), 4 (the evaluation model)
ROMAN = {"I": 1, "II": 2, "III": 3, "IV": 4, "V": 5, "VI": 6, "VII": 7, "VIII": 8, "IX": 9, "X": 10}
_NUM = r"(?:[IVX]+|\d+)"
_NAMED = re.compile(r"\b(Tables?|Figs?\.?|Figures?)\s+(" + _NUM + r"(?:\s*(?:,|and|&)\s*" + _NUM + r")*)")
_SAVES = {"save_table": "table", "save_figure": "fig"}


def paper_items(text: str) -> set[str]:
    """The paper's tables and figures that ``text`` names, as save-name prefixes ("table4", "fig9")."""
    out = set()
    for kind, nums in _NAMED.findall(text):
        prefix = "table" if kind.startswith("Table") else "fig"
        for n in re.findall(_NUM, nums):
            out.add(f"{prefix}{ROMAN[n] if n in ROMAN else int(n)}")
    return out


def map_rows(text: str) -> dict[str, str]:
    """Lesson number ("01".."09") -> the cell of the map's column "the paper"."""
    lines = [ln for ln in text.splitlines() if ln.lstrip().startswith("|")]
    header = next(([c.strip() for c in ln.strip().strip("|").split("|")] for ln in lines
                   if "the paper" in ln), None)
    if header is None:
        raise ValueError(f"{MAP}: no table with a column 'the paper'")
    col = header.index("the paper")
    rows = {}
    for ln in lines:
        cells = [c.strip() for c in ln.strip().strip("|").split("|")]
        if re.fullmatch(r"\d\d", cells[0]) and len(cells) > col:
            rows[cells[0]] = cells[col]
    return rows


def saved_names(source: str) -> list[str]:
    """The names (or an f-string name's leading text) of the ``save_table`` / ``save_figure`` calls
    in Python ``source``; IPython magic lines are dropped first."""
    tree = ast.parse("\n".join("" if ln.lstrip().startswith(("%", "!")) else ln for ln in source.splitlines()))
    out = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Call) and len(node.args) >= 2):
            continue
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
        if name not in _SAVES:
            continue
        arg = node.args[1]
        if isinstance(arg, ast.JoinedStr):
            arg = arg.values[0] if arg.values else ast.Constant("")
        if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
            out.append(f"{_SAVES[name]}:{arg.value}")
    return out


def row_problems(cell: str, path: Path) -> tuple[list[str], list[str]]:
    """What a map row's ``cell`` names that the lesson ``path`` does not save (diagrams aside), and
    what the lesson saves that the row does not name."""
    named, saved = paper_items(cell), lesson_saves(path)
    return sorted(named - saved - DIAGRAMS), sorted(saved - named)


def lesson_saves(path: Path) -> set[str]:
    """The paper's tables and figures ``path``'s code cells save, as save-name prefixes."""
    nb = json.loads(path.read_text())
    out = set()
    for c in nb["cells"]:
        if c["cell_type"] != "code":
            continue
        for s in saved_names("".join(c["source"])):
            kind, name = s.split(":", 1)
            m = re.match(rf"({kind}\d+)_", name)
            if m:
                out.add(m.group(1))
    return out


# --------------------------------------------------------------------------- the readers, by hand
def test_paper_items_by_hand():
    assert paper_items("eq. (3), Tables II and IV, Figs. 5, 6 and 9") == {"table2", "table4", "fig5", "fig6", "fig9"}
    assert paper_items("Algorithm 1, layer 1 (Fig. 4)") == {"fig4"}
    assert paper_items("Sec. IV (dataset), the rectangle metric") == set()
    assert paper_items("Table I; Figure 7") == {"table1", "fig7"}


def test_saved_names_by_hand():
    src = ('artifacts.save_table(t.drop(columns="x"), "table3_ablation", caption="a, b")\n'
           'for case in (1, 2):\n    save_figure(fig, f"fig3_case{case}")\n'
           '%matplotlib inline\nartifacts.save_facts("table1", {})\nartifacts.save_figure(fig)\n')
    assert saved_names(src) == ["table:table3_ablation", "fig:fig3_case"]


def test_map_rows_by_hand():
    text = ("| # | lesson | the paper | CI |\n|---|---|---|---|\n| 08 | [A](08_a.ipynb) | Table III | 1 s |\n"
            "| 09 | [D](09_d.ipynb) | Tables II and IV, Fig. 9 | 2 s |\n")
    assert map_rows(text) == {"08": "Table III", "09": "Tables II and IV, Fig. 9"}
    with pytest.raises(ValueError, match="no table with a column 'the paper'"):
        map_rows("| # | lesson |\n|---|---|\n")


def test_a_misplaced_table_would_be_caught(tmp_path):
    """The contradiction issue 43 found: the map placed Table IV and Fig. 9 in 08, 09 saves them."""
    for name, calls in (("08_a.ipynb", ['artifacts.save_table(t3, "table3_ablation")']),
                        ("09_d.ipynb", ['artifacts.save_table(t4, "table4_iou")\n',
                                        'artifacts.save_figure(fig, f"fig9_iou_{k}")'])):
        (tmp_path / name).write_text(json.dumps({"cells": [{"cell_type": "code", "source": calls}]}))
    assert row_problems("Tables III and IV, Fig. 9", tmp_path / "08_a.ipynb") == (["fig9", "table4"], [])
    assert row_problems("Table II", tmp_path / "09_d.ipynb") == (["table2"], ["fig9", "table4"])
    assert row_problems("Table IV and Fig. 9", tmp_path / "09_d.ipynb") == ([], [])
    assert row_problems("Fig. 4", tmp_path / "08_a.ipynb") == ([], ["table3"])   # a diagram is never saved


# --------------------------------------------------------------------------- the repository's map
ROWS = map_rows(MAP.read_text())


def test_the_map_has_a_row_per_lesson():
    assert sorted(ROWS) == sorted(NOTEBOOKS), f"{MAP}: rows {sorted(ROWS)}, lessons {sorted(NOTEBOOKS)}"


@pytest.mark.parametrize("num", sorted(NOTEBOOKS))
def test_the_map_row_matches_what_the_lesson_saves(num):
    missing, unnamed = row_problems(ROWS.get(num, ""), NOTEBOOKS[num])
    assert not missing, f"{MAP}: row {num} names {missing}, which {NOTEBOOKS[num].name} does not save"
    assert not unnamed, f"{NOTEBOOKS[num].name} saves {unnamed}, which {MAP}'s row {num} does not name"


def test_no_table_or_figure_in_two_rows():
    seen: dict[str, list[str]] = {}
    for num, cell in ROWS.items():
        for item in paper_items(cell):
            seen.setdefault(item, []).append(num)
    twice = {k: v for k, v in seen.items() if len(v) > 1}
    assert not twice, f"{MAP}: named in more than one row: {twice}"
