"""Where a run's figures, tables and facts go (used by notebooks and ``reproduce``).

``bnsae reproduce`` sets ``$BNSAE_OUT`` to its output folder before it
executes the notebooks; each notebook hands its figures and tables to
:func:`save_figure` / :func:`save_table`, which write PNG, CSV and Markdown
there (atomically). Without ``$BNSAE_OUT`` (interactive use, plain nbmake
runs) nothing is written and the functions return None.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd

from .cache import atomic_path, atomic_write_text

OUT_ENV = "BNSAE_OUT"


def out_dir() -> Path | None:
    env = os.environ.get(OUT_ENV)
    if not env:
        return None
    p = Path(env)
    for sub in ("figures", "tables", "facts"):
        (p / sub).mkdir(parents=True, exist_ok=True)
    return p


def save_figure(fig, name: str, dpi: int = 110) -> Path | None:
    d = out_dir()
    if d is None:
        return None
    path = d / "figures" / f"{name}.png"
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi, bbox_inches="tight")
    return path


def save_table(df, name: str, caption: str = "", float_format: str = "{:.2f}") -> Path | None:
    d = out_dir()
    if d is None:
        return None
    csv = d / "tables" / f"{name}.csv"
    with atomic_path(csv) as tmp:
        df.to_csv(tmp, index=not _default_index(df))
    atomic_write_text(d / "tables" / f"{name}.md", markdown_table(df, float_format) + "\n")
    if caption:
        atomic_write_text(d / "tables" / f"{name}.caption.txt", caption)
    return csv


def save_facts(name: str, facts: dict) -> Path | None:
    d = out_dir()
    if d is None:
        return None
    path = d / "facts" / f"{name}.json"
    atomic_write_text(path, json.dumps(facts, indent=1, default=str))
    return path


def _default_index(df) -> bool:
    return isinstance(df.index, pd.RangeIndex)


def markdown_table(df, float_format: str = "{:.2f}") -> str:
    """A GitHub Markdown table (no tabulate dependency)."""
    d = df if _default_index(df) else df.reset_index()

    def fmt(v):
        if isinstance(v, (float, np.floating)):
            return "n/a" if np.isnan(v) else float_format.format(v)
        return str(v)
    head = "| " + " | ".join(map(str, d.columns)) + " |"
    sep = "|" + "|".join("---" for _ in d.columns) + "|"
    rows = ["| " + " | ".join(fmt(v) for v in row) + " |" for row in d.itertuples(index=False)]
    return "\n".join([head, sep, *rows])
