"""How the `e4p` command shows the service's answers in a terminal: rich tables that read on
80 columns (short headers, sizes in KiB/MiB, times to the minute, long names folded whole),
and one record as field/value lines."""

from __future__ import annotations

import json

from rich import box
from rich.console import Console
from rich.table import Table


def table(rows: list[dict], columns: list[str], title: str | None = None) -> None:
    console = Console()
    t = Table(title=title, box=box.SIMPLE_HEAD, pad_edge=False)  # no side rules: room for the cells
    if rows:  # a column no row fills (no task_index, no fps known) only takes room
        columns = [c for c in columns if any(r.get(c) is not None for r in rows)]
    cells = [[cell(r.get(c), c) for c in columns] for r in rows]
    # a time may break between its date and its hour; every other column is wanted whole
    want = [10 if c.endswith("_at") else max([len(HEADERS.get(c, c))] + [len(row[i]) for row in cells])
            for i, c in enumerate(columns)]
    spare = console.width - sum(want) - (3 * (len(columns) - 1) + 2)  # a space and padding between, an edge each side
    for c, w in zip(columns, want):
        # a name keeps one line where the row leaves it room, else gives up what the row lacks and
        # folds onto the next lines, whole; the others are left as wide as they want
        least = 10 if c.endswith("_at") else max(8, w + min(spare, 0)) if c == "name" else None
        t.add_column(HEADERS.get(c, c), overflow="fold", min_width=least)
    for row in cells:
        t.add_row(*row)
    console.print(t)


def record(row: dict, columns: list[str], title: str) -> None:
    """One row as field/value lines: a job's error or a dataset's sha256 reads whole, where a
    one-row table on an 80-column terminal cut every cell to a few characters."""
    t = Table(title=title, box=box.SIMPLE, show_header=False, pad_edge=False)
    t.add_column(style="bold", no_wrap=True)
    t.add_column(overflow="fold")
    for c in columns:
        t.add_row(HEADERS.get(c, c), cell(row.get(c), c))
    Console().print(t)


# a table's header for a field whose API name would take most of an 80-column terminal's row
HEADERS = {"n_episodes": "episodes", "n_frames": "frames", "size_bytes": "size", "task_index": "task",
           "action_horizon": "horizon", "n_flow_times": "flow times", "auto_diagnose": "auto",
           "created_at": "created", "started_at": "started", "seen_at": "seen", "computed_at": "computed"}


def cell(v, column: str = "") -> str:
    if column == "size_bytes" and isinstance(v, int):
        return size(v)
    if column == "progress" and isinstance(v, (int, float)):
        return f"{v:.0%}"
    if column.endswith("_at") and isinstance(v, str):
        return v[:16].replace("T", " ")  # to the minute, UTC as the API gives it
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (dict, list)):
        return json.dumps(short(v))
    return "" if v is None else str(v)


def size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} B" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024


def short(v):
    """Floats inside a table cell to 4 significant digits (a window's t_pm, a π), as lone floats are."""
    if isinstance(v, float):
        return float(f"{v:.4g}")
    if isinstance(v, dict):
        return {k: short(x) for k, x in v.items()}
    if isinstance(v, list):
        return [short(x) for x in v]
    return v
