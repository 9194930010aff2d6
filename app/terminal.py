"""How the `e4p` command shows the service's answers in a terminal: rich tables that read on
80 columns (short headers, sizes in KiB/MiB, times to the minute, long names folded whole),
and one record as field/value lines."""

from __future__ import annotations

import json

from rich import box
from rich.console import Console
from rich.table import Table


def table(rows: list[dict], columns: list[str], title: str | None = None, empty: str | None = None) -> None:
    """`empty`: the line to print for no rows, where a bare header said nothing of why or what to do."""
    console = Console()
    if not rows and empty is not None:
        console.print(empty, markup=False, highlight=False)
        return
    # no edges, and between columns one space of padding beside the blank rule: room for the cells
    t = Table(title=title, box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False, padding=(0, 1, 0, 0))
    if rows:  # a column no row fills (no tasks, no fps known) only takes room
        columns = [c for c in columns if any(r.get(c) not in (None, []) for r in rows)]
    cells = [[cell(r.get(c), c) for c in columns] for r in rows]
    widths = [max([len(HEADERS.get(c, c))] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
    excess = sum(widths) + 2 * (len(columns) - 1) - console.width  # a blank rule and a space between
    # What gives way when the row is too wide: first a time, between its date and its hour, then a
    # name, folding (to 8 at least), then a run's windows and π, one source a line, then its admission
    # and its figures' headers, a word a line, and a success's interval; every other column is wanted
    # whole, and rich narrows the widest of what is left (a job's message). Set here as
    # maximum widths: rich narrows the widest column first, whatever it is (a success count and its
    # interval, beside windows it had left wider than their sources), and a minimum width then pushed
    # the row past the terminal's edge.
    def longest_word(i):  # of its cells and of its header (a two-word header takes two lines)
        return max(len(w) for text in [HEADERS.get(columns[i], columns[i])] + [row[i] for row in cells]
                   for w in text.split() or [""])
    for give, least in ((lambda c: c.endswith("_at"), lambda i: 10), (lambda c: c == "name", lambda i: 8),
                        (lambda c: c in ("windows", "pi"), longest_word),
                        # then a probe's "native (probe)" and the figures' two-word headers, a word a line
                        (lambda c: c in ("admission", "final_val_loss", "action_mse"), longest_word),
                        # and last a success count, its interval on a line of its own
                        (lambda c: c == "success", lambda i: max(len(r[i].split(", ")[0]) + 1 for r in cells))):
        for i, c in enumerate(columns):
            if excess > 0 and give(c) and widths[i] > least(i):
                cut = min(excess, widths[i] - least(i))
                widths[i] -= cut
                excess -= cut
    for c, w in zip(columns, widths):
        t.add_column(HEADERS.get(c, c), overflow="fold", max_width=w)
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


# a table's header for a field whose API name would take most of an 80-column terminal's row, or
# misread it: a dataset's `tasks` are its task numbers, and "tasks  1" read as a count of one
HEADERS = {"n_episodes": "episodes", "n_frames": "frames", "size_bytes": "size", "task_index": "task",
           "tasks": "task", "action_horizon": "horizon", "n_flow_times": "flow times", "auto_diagnose": "auto",
           "created_at": "created", "started_at": "started", "seen_at": "seen", "computed_at": "computed",
           "run_id": "run", "final_val_loss": "val loss", "action_mse": "action MSE"}


def cell(v, column: str = "") -> str:
    if column == "size_bytes" and isinstance(v, int):
        return size(v)
    if column == "progress" and isinstance(v, (int, float)):
        return f"{v:.0%}"
    if column == "tasks" and isinstance(v, list):  # a dataset's: the numbers, named in `datasets show`
        return ",".join(str(t["task_index"]) for t in v)
    if column in ("windows", "pi", "loss_weights", "t_ranges", "datasets", "dataset_ids", "boundary_ids",
                  "source_weights") \
            and isinstance(v, dict) and all(isinstance(x, (int, float, list)) for x in v.values()):
        # source=value with no space inside one: a narrow column wraps between sources, where the JSON
        # broke "[0.0," from "1.0]" over lines
        def g(x):
            return "[" + ",".join(f"{y:.4g}" for y in x) + "]" if isinstance(x, list) else f"{x:.4g}"
        return " ".join(f"{k}={g(x)}" for k, x in v.items())
    if column in ("kinds", "context_keys") and isinstance(v, list) and v and all(isinstance(x, str) for x in v):
        return ", ".join(v)  # as --kinds and --context-keys take them: ["describe", "train"] read as code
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


def success(ev: dict | None) -> str | None:
    """A closed-loop evaluation as `successes/episodes [95% interval]`."""
    if not ev:
        return None
    return f"{ev['successes']}/{ev['episodes']} [{ev['ci_low']:.3f}, {ev['ci_high']:.3f}]"
