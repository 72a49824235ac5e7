"""The one table writer: every table is a :class:`Table` (its JSON document, Markdown, CSV rows
and figures), written by :func:`write_table` as ``NAME.json``, ``NAME.csv``, ``NAME.md`` and one
PNG per figure, each file atomically (``runkit.atomicio``): a run killed while writing leaves
the previous complete file, never half of one."""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runkit.atomicio import atomic_open, atomic_write_text


@dataclass
class Table:
    name: str  # file stem: table2 -> table2.json, table2.csv, table2.md
    doc: Any  # the JSON document
    markdown: str
    columns: list[str]  # CSV header
    rows: list[list] = field(default_factory=list)  # CSV rows
    # PNG file name -> a function drawing it (a matplotlib Figure); a figure that fails to draw
    # is reported and skipped: the table is the product
    figures: dict[str, Callable[[], Any]] = field(default_factory=dict)


def json_text(doc: Any) -> str:
    """JSON as every results file is written: indent 1, numpy scalars as floats, final newline."""
    return json.dumps(doc, indent=1, default=float) + "\n"


def write_json(path: str | os.PathLike, doc: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json_text(doc))


def csv_text(columns: list[str], rows: list[list]) -> str:
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(columns)
    w.writerows(rows)
    return buf.getvalue()


def save_figure(fig, path: str | os.PathLike) -> Path:
    """Save a matplotlib Figure as PNG at ``path`` atomically."""
    path = Path(path)
    with atomic_open(path) as f:
        fig.savefig(f, format="png")
    return path


def new_figure(figsize: tuple[float, float], dpi: int):
    """A matplotlib Figure on the Agg canvas (no pyplot state, no display needed)."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, dpi=dpi)


def colour_cycle() -> list[str]:
    import matplotlib

    return matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]


def write_table(
    table: Table, out: str | os.PathLike, log: Callable[[str], None] = print, echo: bool = True
) -> list[Path]:
    """Write ``table`` into ``out``: JSON, CSV and Markdown, then its figures; print the Markdown
    (``echo``).  Returns the paths written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{table.name}.{ext}" for ext in ("json", "csv", "md")]
    write_json(paths[0], table.doc)
    atomic_write_text(paths[1], csv_text(table.columns, table.rows))
    atomic_write_text(paths[2], table.markdown)
    if echo:
        print(table.markdown, end="", flush=True)
    for name, draw in table.figures.items():
        try:
            paths.append(save_figure(draw(), out / name))
        except Exception as e:  # noqa: BLE001  (a plotting problem must not lose the table)
            log(f"{name} failed: {type(e).__name__}: {e}")
    return paths
