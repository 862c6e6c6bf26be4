"""The course as a reader meets it (issue 43, items 4 and 7): bnsae.course.write_index links every
executed lesson in course order with the notation table; bnsae.lesson.what_we_found renders a run's
numbers beside the paper's."""
from __future__ import annotations

import json
import re

import nbformat
import pytest

from bnsae import course, lesson


def _lesson(folder, name, title):
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_markdown_cell(f"# {title}\n\n## What you will learn"),
                                         nbformat.v4.new_code_cell("x = 1")])
    nbformat.write(nb, folder / name)


@pytest.fixture
def run_folder(tmp_path):
    src = tmp_path / "notebooks"
    src.mkdir()
    for name, title in (("02_b.ipynb", "02 · Second"), ("01_a.ipynb", "01 · First"), ("03_c.ipynb", "03 · Third")):
        _lesson(src, name, title)
    out = tmp_path / "out"
    (out / "notebooks").mkdir(parents=True)
    for stem in ("01_a", "03_c"):                       # 02 did not run
        (out / "notebooks" / f"{stem}.html").write_text("<html>executed</html>")
    (out / "facts").mkdir()
    (out / "facts" / "run.json").write_text(json.dumps({"steps": [{"step": "01_a", "seconds": 12.4},
                                                                  {"step": "03_c", "seconds": 7.0}]}))
    (out / "REPORT.html").write_text("<html>report</html>")
    notation = tmp_path / "notation.md"
    notation.write_text("# Notation\n\n| symbol | meaning | code name | paper |\n|---|---|---|---|\n"
                        "| $\\lambda_W$ | weight L1 | `SAEConfig.weight_l1` | Lenz |\n")
    return src, out, notation


def test_index_links_the_lessons_in_course_order(run_folder):
    src, out, notation = run_folder
    path = course.write_index(out, src, notation)
    assert path == out / "index.html"
    page = path.read_text()
    links = re.findall(r'href="(notebooks/[^"]+)"', page)
    assert links == ["notebooks/01_a.html", "notebooks/03_c.html"]
    assert page.index("01 · First") < page.index("02 · Second") < page.index("03 · Third")
    assert "not executed in this run" in page and "1 without a page here" in page
    assert "12 s" in page and "7 s" in page
    assert 'href="REPORT.html"' in page
    assert "SAEConfig.weight_l1" in page and "<table>" in page      # the notation table, rendered


def test_index_markdown_counts_every_missing_page(run_folder):
    src, out, notation = run_folder
    for p in (out / "notebooks").iterdir():
        p.unlink()
    md, missing = course.index_markdown(out, course.lesson_paths(src), notation=None)
    assert missing == 3 and md.count("not executed in this run") == 3
    assert "Notation" not in md


def test_index_errors_name_the_folder_and_the_file(tmp_path, run_folder):
    src, out, notation = run_folder
    with pytest.raises(FileNotFoundError, match="no output folder"):
        course.write_index(tmp_path / "nope", src, notation)
    with pytest.raises(FileNotFoundError, match="no lessons"):
        course.lesson_paths(tmp_path / "out")
    (out / "facts" / "run.json").write_text("{broken")
    with pytest.raises(ValueError, match="run.json: not valid JSON"):
        course.write_index(out, src, notation)


def test_the_repository_course_has_nine_titled_lessons():
    paths = course.lesson_paths()
    assert [p.name[:2] for p in paths] == [f"{k:02d}" for k in range(1, 10)]
    assert all(course.lesson_title(p).startswith(p.name[:2]) for p in paths)
    assert course.NOTATION.is_file()


def test_what_we_found_table_by_hand():
    md = lesson.what_we_found([{"quantity": "test accuracy (%)", "ours": 93.456, "paper": 95.51, "verdict": "below"},
                               {"quantity": "groups | unit", "ours": float("nan")},
                               {"quantity": "seeds", "ours": "3 of 3", "paper": None}],
                              "  One sentence on what it means. ")
    assert md.data.splitlines() == [
        "| quantity | ours | paper | verdict |", "|---|---|---|---|",
        "| test accuracy (%) | 93.46 | 95.51 | below |",
        "| groups \\| unit | - | - | - |",
        "| seeds | 3 of 3 | - | - |", "", "One sentence on what it means."]
    assert lesson.found_table([{"quantity": "q", "ours": 1.23456}], digits=3).endswith("| q | 1.235 | - | - |")


def test_what_we_found_bad_rows():
    with pytest.raises(ValueError, match="no rows"):
        lesson.found_table([])
    with pytest.raises(ValueError, match="row 1 has no ours"):
        lesson.found_table([{"quantity": "a", "ours": 1}, {"quantity": "b"}])
    with pytest.raises(ValueError, match="one sentence"):
        lesson.what_we_found([{"quantity": "a", "ours": 1}], " ")
