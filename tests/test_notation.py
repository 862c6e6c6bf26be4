"""The lessons speak one notation (issue 43, item 2): docs/notation.md's tables list every symbol
the lessons' markdown math uses, each symbol once.

What is checked ("governed"), in the ``$...$`` and ``$$...$$`` spans of every notebook's markdown
(code spans removed first):

- every Greek letter with its subscript, e.g. ``\\lambda_W``, ``\\sigma_{\\min}``, ``\\mu_{\\mathcal B}``
  (a superscript before the subscript is dropped: ``\\sigma^2_{\\mathcal B}`` is ``\\sigma_{\\mathcal B}``);
- every named function ``\\mathrm{..}`` / ``\\operatorname{..}`` outside a Greek letter's subscript;
- the layer symbols ``W_k``, ``b_k``, ``h_k`` with a digit ``k``.

Not governed: other Latin letters and indices (lesson-local: $i$, $k$, $p_1$, $D_{ik}$), LaTeX
operators and spacing, and :data:`GENERIC_FUNCTIONS`, the ordinary mathematical functions that
mean the same in every text.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTATION = REPO / "docs" / "notation.md"
NOTEBOOKS = sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb"))

# ordinary functions, the same in every text: not symbols of this course
GENERIC_FUNCTIONS = {"Area", "Multinomial", "atan2", "diag", "std", "top", "argmax", "argmin", "sign"}

GREEK = ("alpha|beta|gamma|delta|epsilon|varepsilon|zeta|eta|theta|vartheta|iota|kappa|lambda|mu|nu|"
         "xi|pi|rho|sigma|tau|upsilon|phi|varphi|chi|psi|omega|Gamma|Delta|Theta|Lambda|Xi|Pi|Sigma|"
         "Upsilon|Phi|Psi|Omega")
_BRACED = r"\{(?:[^{}]|\{[^{}]*\})*\}"
_GREEK_RE = re.compile(r"\\(" + GREEK + r")(?![A-Za-z])(?:\^(?:" + _BRACED + r"|[^{\\\s]))?"
                       r"(_(?:" + _BRACED + r"|\\[A-Za-z]+|[A-Za-z0-9]))?")
_FUNC_RE = re.compile(r"\\(?:mathrm|operatorname)\{([^{}]*)\}")
_LAYER_RE = re.compile(r"(?<![\\A-Za-z])([Wbh])_(?:\{(\d)\}|(\d))(?![\d,])")
_MATH_RE = re.compile(r"\$\$(.+?)\$\$|\$(.+?)\$", re.S)


def _norm(tok: str) -> str:
    return re.sub(r"\s+", "", tok)


def tokens(math: str) -> set[str]:
    """The governed symbols of one math span (module doc)."""
    out = set()
    for m in _GREEK_RE.finditer(math):
        out.add(_norm("\\" + m.group(1) + (m.group(2) or "")))
    rest = _GREEK_RE.sub(" ", math)
    out |= {"\\mathrm{" + f.strip() + "}" for f in _FUNC_RE.findall(rest) if f.strip() not in GENERIC_FUNCTIONS}
    out |= {f"{m.group(1)}_{m.group(2) or m.group(3)}" for m in _LAYER_RE.finditer(rest)}
    return out


def math_spans(markdown: str) -> list[str]:
    text = re.sub(r"```.*?```", " ", markdown, flags=re.S)
    text = re.sub(r"`[^`\n]*`", " ", text)
    return [m.group(1) or m.group(2) for m in _MATH_RE.finditer(text)]


def table_symbols() -> list[str]:
    """The governed symbols in the first column of docs/notation.md's tables, in order."""
    out = []
    for line in NOTATION.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if not line.lstrip().startswith("|") or len(cells) < 4 or cells[0] in ("symbol", "") \
                or set(cells[0]) <= set("-: "):
            continue
        for span in math_spans(cells[0]):
            out += sorted(tokens(span))
    return out


def lesson_tokens(path: Path) -> dict[str, set[int]]:
    """Governed symbol -> the markdown cells (indices) of ``path`` that use it."""
    nb = json.loads(path.read_text())
    found: dict[str, set[int]] = {}
    for i, c in enumerate(nb["cells"]):
        if c["cell_type"] != "markdown":
            continue
        for span in math_spans("".join(c["source"])):
            for t in tokens(span):
                found.setdefault(t, set()).add(i)
    return found


def test_tokens_by_hand():
    assert tokens(r"\sigma^2_{\mathcal B} + \lambda_W \mathrm{sigm}(W_2 h_1 + b_2)") == \
        {r"\sigma_{\mathcalB}", r"\lambda_W", r"\mathrm{sigm}", "W_2", "h_1", "b_2"}
    assert tokens(r"\rho_{\mathrm{cov}} \le \operatorname{std}(x)") == {r"\rho_{\mathrm{cov}}"}
    assert tokens(r"\lambda_{\text{ft},W} \sum \sqrt{W_{2,ij}^2 + \epsilon}") == {r"\lambda_{\text{ft},W}", r"\epsilon"}
    assert tokens(r"\beta_G m^2, \betaX") == {r"\beta_G"}        # \betaX is no Greek letter
    assert math_spans("a `$x$` b $\\mu_k$ and $$\\tau$$") == [r"\mu_k", r"\tau"]


def test_notation_table_lists_each_symbol_once():
    syms = table_symbols()
    assert len(syms) > 30, f"{NOTATION}: only {len(syms)} symbols read"
    dup = sorted({s for s in syms if syms.count(s) > 1})
    assert not dup, f"{NOTATION}: symbols listed twice: {dup}"
    for clash in (r"\lambda_1", r"\lambda_g"):          # the drift issue 43 names
        assert clash not in syms


def test_a_clashing_symbol_would_be_caught():
    allowed = set(table_symbols())
    for bad in (r"N \lambda_1 \sum W^2", r"\lambda_g L_W", r"\sigma_{\text{sig}}(a)"):
        assert tokens(bad) - allowed, bad


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name[:2] for p in NOTEBOOKS])
def test_lessons_use_only_the_table_symbols(path):
    allowed = set(table_symbols())
    unknown = {t: cells for t, cells in lesson_tokens(path).items() if t not in allowed}
    assert not unknown, f"{path.name}: symbols not in docs/notation.md: " + \
        ", ".join(f"{t} (markdown cells {sorted(c)})" for t, c in sorted(unknown.items()))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name[:2] for p in NOTEBOOKS])
def test_sigma_is_never_the_sigmoid(path):
    """sigm is the sigmoid; sigma only a standard deviation (docs/notation.md)."""
    nb = json.loads(path.read_text())
    bad = [i for i, c in enumerate(nb["cells"]) if c["cell_type"] == "markdown"
           for span in math_spans("".join(c["source"]))
           if re.search(r"\\sigma\s*(?:\(|\\big|\\left|\^\{-1\})", span)]
    assert not bad, f"{path.name}: sigma used as the sigmoid in markdown cells {sorted(set(bad))}"
