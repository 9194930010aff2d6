"""Generated demonstrations written as a station would upload them: a LeRobot
v3.0 folder (optionally zipped) or one Parquet file."""

from __future__ import annotations

from pathlib import Path

from ..data import write_lerobot, write_parquet, zip_folder
from .experts import PmKnobs, demonstrations
from .tasks import FULL, NARROW, Conditions, Task, get_task

DESCRIPTIONS = {"insert": "insert the peg into the slot", "coarse": "drop the peg into the wide slot",
                "plug": "insert the plug into the socket opposite the marker"}
DEFAULT_TASK = {"pt": "insert", "pm": "insert", "tm": "plug"}
# teleop is collected at one station, a handheld device anywhere
DEFAULT_CONDITIONS = {"pt": NARROW, "pm": FULL, "tm": FULL}


def conditions_named(name: str | None, source: str) -> Conditions:
    if name is None:
        return DEFAULT_CONDITIONS[source]
    if name not in ("full", "narrow"):
        raise ValueError(f"conditions must be 'full' or 'narrow', got {name!r}")
    return FULL if name == "full" else NARROW


def write_demonstrations(out: str | Path, *, source: str, episodes: int, task: str | Task | None = None,
                         conditions: Conditions | str | None = None, seed: int = 0, pm: PmKnobs | None = None,
                         format: str = "lerobot", fps: float = 10.0) -> Path:
    """Generate and write; `format` is 'lerobot' (a v3.0 folder), 'lerobot-zip' or 'parquet'.
    Returns the path written (the folder, the .zip or the .parquet)."""
    if source not in DEFAULT_TASK:
        raise ValueError(f"source must be pt, pm or tm, got {source!r}")
    t = get_task(task or DEFAULT_TASK[source]) if not isinstance(task, Task) else task
    cond = conditions if isinstance(conditions, Conditions) else conditions_named(conditions, source)
    frames = demonstrations(t, source, episodes, cond, seed, pm)
    out = Path(out)
    if format == "parquet":
        import numpy as np

        out.parent.mkdir(parents=True, exist_ok=True)
        return write_parquet(frames, out, fps=fps, task_index=np.full(frames.n_frames, t.task_index))
    if format not in ("lerobot", "lerobot-zip"):
        raise ValueError(f"format must be 'lerobot', 'lerobot-zip' or 'parquet', got {format!r}")
    folder = out.with_suffix("") if format == "lerobot-zip" else out
    write_lerobot(frames, folder, version="v3.0", fps=fps, task=DESCRIPTIONS.get(t.name, t.name),
                  task_id=t.task_index)
    if format == "lerobot":
        return folder
    import shutil

    path = zip_folder(folder, out if out.suffix == ".zip" else out.with_suffix(".zip"))
    shutil.rmtree(folder)
    return path
