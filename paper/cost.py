"""Table 4: parameters and MACs (``enhance.cost``, the thop 0.0.31 convention) at 1024 x 512
beside the paper's figures.  No training."""

from __future__ import annotations

from enhance.cost import TABLE4, format_table4, table4_rows
from paper.runner import Context
from paper.tables import Table

SIZE = (1024, 512)
COLUMNS = ["model", "params", "paper_mparams", "gmacs", "paper_gmacs", "ratio", "gflops"]


def cost_rows(models: list[str], size: tuple[int, int] = SIZE) -> list[dict]:
    """``enhance.cost.table4_rows`` (params, GMACs, GFLOPs beside Table 4) of ``models`` at
    ``size``, each row also naming the size."""
    from enhance.models import build

    rows = table4_rows({m: build(m) for m in models}, size)
    for r in rows:
        r["size"] = list(size)
    return rows


def table4(ctx: Context) -> Table:
    rows = cost_rows(list(TABLE4))
    return Table(
        "table4",
        rows,
        "# Table 4: model cost\n\n" + format_table4(rows, SIZE),
        COLUMNS,
        [[r.get(c, "") for c in COLUMNS] for r in rows],
    )
