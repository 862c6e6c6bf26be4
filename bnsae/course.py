"""The course readable without running it (issue 43, item 7): ``index.html`` beside ``REPORT.html``.

``bnsae reproduce`` executes every lesson and writes each one's HTML rendering to
``OUT/notebooks/NN_name.html`` (:mod:`bnsae.html`). :func:`write_index` writes ``OUT/index.html``:
the lessons in course order (the order of ``notebooks/NN_*.ipynb``), each linked to its executed
page with its title and, where ``OUT/facts/run.json`` holds them, its seconds in this run; a lesson
with no page in ``OUT`` is listed as not executed (and counted), never silently dropped. Under the
list: a link to ``REPORT.html`` and the notation table of ``docs/notation.md``, so a student can
read the whole course, outputs included, in a browser.
"""
from __future__ import annotations

import html
import json
import re
from pathlib import Path

import nbformat

from .cache import atomic_write_text
from .html import markdown_page

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS_DIR = REPO / "notebooks"
NOTATION = REPO / "docs" / "notation.md"
# MathJax typesets the notation table's $...$ where the browser is online; offline the TeX stays readable
_MATHJAX = ('<script>window.MathJax = {tex: {inlineMath: [["$", "$"]]}};</script>\n'
            '<script async src="https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-chtml.js"></script>\n')


def lesson_paths(folder: Path | None = None) -> list[Path]:
    """The lessons ``NN_*.ipynb`` of ``folder`` (default: the repository's ``notebooks/``) in course order."""
    folder = Path(folder) if folder else NOTEBOOKS_DIR
    paths = sorted(folder.glob("[0-9][0-9]_*.ipynb"))
    if not paths:
        raise FileNotFoundError(f"{folder}: no lessons NN_*.ipynb found")
    return paths


def lesson_title(path: Path) -> str:
    """The first ``# `` heading of the notebook's first markdown cell, else the file's stem."""
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "markdown":
            m = re.search(r"^#\s+(.+)$", cell.source, re.M)
            if m:
                return m.group(1).strip()
            break
    return path.stem


def _step_seconds(out: Path) -> dict:
    facts = out / "facts" / "run.json"
    if not facts.is_file():
        return {}
    try:
        steps = json.loads(facts.read_text()).get("steps", [])
    except json.JSONDecodeError as e:
        raise ValueError(f"{facts}: not valid JSON ({e.msg}, line {e.lineno})") from None
    return {s["step"]: s.get("seconds") for s in steps if isinstance(s, dict) and "step" in s}


def index_markdown(out: Path, lessons: list[Path], notation: Path | None = NOTATION) -> tuple[str, int]:
    """The index page as Markdown and the number of lessons without an executed page in ``out``."""
    secs = _step_seconds(out)
    rows, missing = [], 0
    for p in lessons:
        page = out / "notebooks" / f"{p.stem}.html"
        title = html.escape(lesson_title(p)).replace("|", "\\|")
        if page.is_file():
            s = secs.get(p.stem)
            rows.append(f"| [{title}](notebooks/{page.name}) | {'-' if s is None else f'{s:.0f} s'} |")
        else:
            missing += 1
            rows.append(f"| {title} | not executed in this run |")
    lines = ["# The course, executed", "",
             f"The {len(lessons)} lessons in course order, each as this run executed it, outputs included"
             + (f"; {missing} without a page here." if missing else "."), "",
             "| lesson | seconds in this run |", "|---|---|", *rows, ""]
    if (out / "REPORT.html").is_file():
        lines += ["The run's report: [REPORT.html](REPORT.html).", ""]
    if notation is not None and Path(notation).is_file():
        text = Path(notation).read_text()
        lines += [re.sub(r"^# ", "## ", text, count=1, flags=re.M)]
    return "\n".join(lines), missing


def write_index(out_dir, notebooks: Path | None = None, notation: Path | None = NOTATION) -> Path:
    """Write ``out_dir/index.html`` (module doc) and return its path; ``out_dir`` must exist."""
    out = Path(out_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"{out}: no output folder to index (run the course first)")
    md, _ = index_markdown(out, lesson_paths(notebooks), notation)
    page = markdown_page(md, out, "The course, executed").replace("</head>", _MATHJAX + "</head>", 1)
    path = out / "index.html"
    atomic_write_text(path, page)
    return path
