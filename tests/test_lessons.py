"""The notebooks as lessons (issue 14): every notebook opens with what the reader will learn
and which part of the paper it covers, typesets at least one equation, ends with a computed
"What we found", exercises and a link to the next lesson, and states no result number in
prose: a figure with a % sign or a decimal point in markdown must be one of the paper's (or
Lenz's, Jiang's) and say so, inside a parenthesis that names its source, e.g.
"(paper, Table I: 95.5%)" or "(Lenz et al., recalled: 73.9%)". Our own numbers are printed by
code cells. Text inside code spans, fenced code and math is not prose (parameter values in
exercises such as ``MASK_THRESHOLD = 0.9`` are instructions, not results).

The course map ``notebooks/README.md`` lists every lesson.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb"))
SOURCES = ("paper", "lenz", "jiang", "shao", "kumra", "morrison")   # what a typed figure may be attributed to
MIN_WORDS = 600                                       # issue 14: 600-1,500 words of prose a notebook


def _cells(path: Path) -> list[tuple[str, str]]:
    nb = json.loads(path.read_text())
    return [(c["cell_type"], "".join(c["source"])) for c in nb["cells"]]


def _markdown(path: Path) -> list[str]:
    return [s for t, s in _cells(path) if t == "markdown"]


def prose(md: str) -> str:
    """Markdown less what is not prose: fenced code, inline code, display and inline math,
    link targets and HTML tags (a link's text stays)."""
    s = re.sub(r"```.*?```", " ", md, flags=re.S)
    s = re.sub(r"\$\$.*?\$\$", " ", s, flags=re.S)
    s = re.sub(r"(?<!\\)\$[^$\n]+?(?<!\\)\$", " ", s)
    s = re.sub(r"`[^`\n]*`", " ", s)
    s = re.sub(r"\]\([^)]*\)", "]", s)
    return re.sub(r"<[^>\n]+>", " ", s)


_NUMBER = re.compile(r"(?<![\w.])\d+(?:\.\d+)?\s?%|(?<![\w.])\d+\.\d+(?![\d])")
_SECTION = re.compile(r"(Sec\.|Section|§|step|steps|Steps|Step)\s*$")
_LEVEL = re.compile(r"\s*(bootstrap |confidence )?interval")      # "a 95% interval": a level, not a result


def unattributed_numbers(md: str) -> list[str]:
    """Numbers with a % sign or a decimal point in the prose of ``md`` that are not inside a
    parenthesis opening with a source name (``SOURCES``), nor section numbers."""
    text = prose(md)
    bad = []
    for m in _NUMBER.finditer(text):
        before = text[:m.start()]
        if _SECTION.search(before) or (m.group(0).endswith("%") and _LEVEL.match(text, m.end())):
            continue
        depth, opened = 0, None
        for i in range(len(before) - 1, -1, -1):       # innermost unclosed '(' before the number
            ch = before[i]
            if ch == ")":
                depth += 1
            elif ch == "(":
                if depth == 0:
                    opened = i
                    break
                depth -= 1
        if opened is not None:
            head = re.sub(r"^[\s*_\[]+", "", before[opened + 1:]).lower()
            if head.startswith(SOURCES):
                continue
        line = text[text.rfind("\n", 0, m.start()) + 1:text.find("\n", m.end()) if "\n" in text[m.end():] else None]
        bad.append(f"{m.group(0).strip()!r} in: {line.strip()[:120]}")
    return bad


def words(md: str) -> int:
    return len(re.findall(r"[A-Za-z][A-Za-z'-]*", prose(md)))


def _ids(paths):
    return [p.stem for p in paths]


# --------------------------------------------------------------------------- the checker itself
def test_the_number_rule_on_constructed_prose():
    ok = ("Our accuracy is printed below (paper, Table I: 95.5%).\n"
          "Lenz's figure (Lenz et al., recalled: 73.9%) used 700 images.\n"
          "Set `MASK_THRESHOLD = 0.9` and rerun; $\\tau = 0.5$ is the default.\n"
          "See Sec. 3.2 and steps 2-6; 24x24x7 = 4032 inputs.\n"
          "A link [notebook 2](02_features.ipynb) and ```\nx = 0.25\n```")
    assert unattributed_numbers(ok) == []
    assert [b.split()[0] for b in unattributed_numbers("We reach 92.4% here.")] == ["'92.4%'"]
    assert len(unattributed_numbers("The gap is 8.41 points (ours, Table III: 3.2%).")) == 2
    assert len(unattributed_numbers("(paper: 95.5%) but ours 93%")) == 1   # the parenthesis has closed
    assert unattributed_numbers("each gap with a 95% bootstrap interval") == []
    assert words("Two words `and code` $x^2$") == 2


# --------------------------------------------------------------------------- the lessons
def test_there_are_lessons():
    assert len(NOTEBOOKS) >= 9


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_opening_section(path):
    """First cell: a title, "What you will learn", the part of the paper it covers and (after
    the first lesson) a link back to the previous notebook."""
    kind, first = _cells(path)[0]
    assert kind == "markdown" and first.lstrip().startswith("# "), f"{path.name}: no title cell"
    assert re.search(r"what you will learn", first, re.I), f"{path.name}: no 'What you will learn'"
    assert re.search(r"\b(Sec(tion|\.)\s*[IVX\d]|eq(uation|s?\.)\s*\(?\d|Table\s+[IVX]+|Fig(ure|s?\.)\s*\d|"
                     r"Algorithm\s+1)", first), f"{path.name}: the opening names no part of the paper"
    i = NOTEBOOKS.index(path)
    if i > 0:
        assert NOTEBOOKS[i - 1].name in first, f"{path.name}: the opening does not link {NOTEBOOKS[i - 1].name}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_typeset_equation(path):
    md = "\n".join(_markdown(path))
    eqs = re.findall(r"\$\$(.+?)\$\$", md, flags=re.S) + re.findall(r"(?<![$\\])\$([^$\n]+?)\$", md)
    assert any("\\" in e or "^" in e or "_" in e for e in eqs), f"{path.name}: no typeset equation"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_what_we_found_is_computed(path):
    """A "What we found" heading, followed by a code cell that computes it."""
    cells = _cells(path)
    at = [k for k, (t, s) in enumerate(cells) if t == "markdown" and re.search(r"^#+\s*What we found", s, re.M | re.I)]
    assert at, f"{path.name}: no 'What we found' section"
    assert any(t == "code" and s.strip() for t, s in cells[at[0] + 1:at[0] + 3]), \
        f"{path.name}: 'What we found' is not followed by a code cell"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_exercises_and_next_link(path):
    md = _markdown(path)
    ex = [s for s in md if re.search(r"^#+\s*Exercises", s, re.M | re.I)]
    assert ex, f"{path.name}: no Exercises section"
    body = re.split(r"^#+\s*Exercises.*$", ex[0], maxsplit=1, flags=re.M | re.I)[1]
    items = re.findall(r"^\s*(?:\d+\.|[-*])\s+\S", body, re.M)
    assert 2 <= len(items) <= 4, f"{path.name}: {len(items)} exercises (2-4 wanted)"
    i = NOTEBOOKS.index(path)
    target = NOTEBOOKS[i + 1].name if i + 1 < len(NOTEBOOKS) else "README.md"
    assert re.search(r"\]\(" + re.escape(target) + r"\)", "\n".join(md)), f"{path.name}: no link to {target}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_no_typed_result_numbers(path):
    bad = [b for s in _markdown(path) for b in unattributed_numbers(s)]
    assert not bad, f"{path.name}: numbers in prose that no source is named for:\n  " + "\n  ".join(bad)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_lesson_length(path):
    n = sum(words(s) for s in _markdown(path))
    assert n >= MIN_WORDS, f"{path.name}: {n} words of prose (at least {MIN_WORDS} wanted)"


def test_course_map_lists_every_lesson():
    text = (REPO / "notebooks" / "README.md").read_text()
    missing = [p.name for p in NOTEBOOKS if f"]({p.name})" not in text]
    assert not missing, f"notebooks/README.md does not link {missing}"
    assert re.search(r"BNSAE_DATA", text), "the course map does not say how to run a lesson on real Cornell data"
