"""Self-contained HTML for sharing a run: ``REPORT.html`` and one page per executed notebook.

``REPORT.md`` links its figures relatively (``figures/*.png``), so it only reads right inside its
output folder. :func:`write_report_html` renders the same Markdown (tables included) with
nbconvert's Markdown renderer and embeds every local image as a ``data:`` URI, so the one file can
be mailed or attached on its own. :func:`write_notebook_html` renders an executed notebook with
nbconvert's ``HTMLExporter`` (its figures are already inline PNG outputs).
"""
from __future__ import annotations

import base64
import html
import mimetypes
import re
from pathlib import Path

from .cache import atomic_write_text

_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 72rem; margin: 2rem auto;
       padding: 0 1rem; line-height: 1.45; color: #1b1b1b; }
table { border-collapse: collapse; margin: 1rem 0; font-size: 0.9rem; }
th, td { border: 1px solid #c8c8c8; padding: 0.25rem 0.6rem; text-align: left; vertical-align: top; }
th { background: #f1f1f1; }
a.anchor-link { visibility: hidden; text-decoration: none; margin-left: 0.3rem; }
h1:hover a.anchor-link, h2:hover a.anchor-link, h3:hover a.anchor-link { visibility: visible; }
img { max-width: 100%; height: auto; display: block; margin: 1rem 0; }
code { background: #f4f4f4; padding: 0 0.2rem; }
"""

_IMG_SRC = re.compile(r'(<img\b[^>]*?\bsrc=")([^"]+)(")', re.I)


def embed_local_images(page: str, base: Path) -> str:
    """Replace ``src`` of every ``<img>`` that names a file under ``base`` by a ``data:`` URI.

    Remote and already-embedded sources are left as they are; a missing file raises
    ``FileNotFoundError`` naming it (a report must not silently lose a figure).
    """
    def sub(m: re.Match) -> str:
        src = html.unescape(m.group(2))
        if re.match(r"^(data:|[a-z][a-z0-9+.-]*://)", src, re.I):
            return m.group(0)
        path = (base / src).resolve()
        if not path.is_file():
            raise FileNotFoundError(f"{path}: image referenced by the report is missing")
        mime = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        return f"{m.group(1)}data:{mime};base64,{data}{m.group(3)}"
    return _IMG_SRC.sub(sub, page)


def markdown_page(markdown: str, base: Path, title: str) -> str:
    """One standalone HTML document from Markdown whose images live relative to ``base``."""
    from nbconvert.filters import markdown2html_mistune
    body = embed_local_images(markdown2html_mistune(markdown), base)
    return (f"<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{html.escape(title)}</title>\n<style>{_STYLE}</style>\n</head>\n<body>\n{body}\n</body>\n</html>\n")


def write_report_html(out: Path) -> Path:
    """``out/REPORT.html`` from ``out/REPORT.md``, figures embedded; returns its path."""
    out = Path(out)
    md_path = out / "REPORT.md"
    if not md_path.is_file():
        raise FileNotFoundError(f"{md_path}: no report to render (run the suite first)")
    md = md_path.read_text()
    first = next((ln for ln in md.splitlines() if ln.startswith("# ")), "# bnsae report")
    path = out / "REPORT.html"
    atomic_write_text(path, markdown_page(md, out, first[2:].strip()))
    return path


def write_notebook_html(nb, path: Path) -> Path:
    """An executed notebook (an ``nbformat`` node) as one HTML page at ``path``."""
    from nbconvert import HTMLExporter
    exporter = HTMLExporter(template_name="lab", embed_images=True)
    body, _ = exporter.from_notebook_node(nb)
    atomic_write_text(Path(path), body)
    return Path(path)
