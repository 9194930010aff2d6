"""The LeRobot dataset folder reader, v2.1 (`data/chunk-XXX/episode_XXXXXX.parquet`, `meta/*.jsonl`) and
v3.0 (`data/chunk-XXX/file-XXX.parquet`, `meta/info.json`, `meta/tasks.parquet`): its data files read
one after another by the Parquet reader, its meta/ for the frame rate, the cameras and the task names."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from .batch import EPISODE_KEY, FRAME_KEY, TASK_KEY, TIME_KEY, Batch, Keys, Opened
from .errors import DatasetError
from .parquet import parquet_batches
from .rate import info_fps
from .replay_buffer import is_zarr


def lerobot_files(root: Path) -> list[Path]:
    # not hidden files: macOS's tar and zip add an AppleDouble "._file-000.parquet" (extended
    # attributes, not Parquet) beside each file, and Finder a __MACOSX/ folder
    if not (root / "data").is_dir():
        return []
    return sorted(p for p in (root / "data").rglob("*.parquet")
                  if not any(part.startswith(".") or part == "__MACOSX" for part in p.relative_to(root).parts))


def not_a_dataset(root: Path) -> str | None:
    """Why a folder is neither a LeRobot dataset nor a zarr replay buffer, with what it holds
    instead (several datasets, a dataset's own data/ folder, its entries); None when it is one.
    The client asks before packing a folder, so a wrong one is not uploaded first."""
    if is_zarr(root) or lerobot_files(root):
        return None
    entries = sorted(p.name for p in root.iterdir() if not p.name.startswith((".", "__MACOSX")))
    datasets = [n for n in entries if (root / n / "data").is_dir() or is_zarr(root / n)]
    if datasets:
        hint = f"it holds the datasets {datasets[:8]}: upload each one on its own"
    elif root.name == "data" or any(n.startswith("chunk-") for n in entries):
        hint = "it looks like a dataset's data/ folder: upload the folder that holds data/ and meta/"
    elif root.name.startswith("chunk-") and root.parent.name == "data":
        hint = ("it looks like one of a dataset's data/chunk-XXX folders: upload the folder that holds data/ and "
                "meta/, two levels up")
    else:
        hint = f"it holds {entries[:8]}" if entries else "it is empty"
    return f"no data/chunk-XXX/*.parquet files: not a LeRobot dataset folder (nor a zarr replay buffer); {hint}"


def _task_names(meta: Path) -> dict[int, str]:
    """LeRobot's task names by task_index: meta/tasks.jsonl (v2.1) or meta/tasks.parquet (v3.0,
    where pandas keeps the name as the frame's index). Names only label the tasks, so a file
    that does not give them gives none rather than refusing the dataset."""
    names: dict[int, str] = {}
    try:
        if (meta / "tasks.parquet").is_file():
            rows = pq.read_table(meta / "tasks.parquet").to_pylist()
            for r in rows:
                name = r.get("task", r.get("__index_level_0__"))
                if isinstance(r.get("task_index"), int) and isinstance(name, str):
                    names[r["task_index"]] = name
        elif (meta / "tasks.jsonl").is_file():
            for line in (meta / "tasks.jsonl").read_text().splitlines():
                r = json.loads(line) if line.strip() else {}
                if isinstance(r.get("task_index"), int) and isinstance(r.get("task"), str):
                    names[r["task_index"]] = r["task"]
    except (pa.ArrowException, OSError, ValueError, AttributeError):
        return {}
    return names


def _media_features(info: dict) -> dict:
    """meta/info.json's cameras: a "video" feature is stored under videos/, not in the data files,
    and an "image" one as a PNG struct the data files' schema cannot size; LeRobot says both."""
    feats = info.get("features")
    if not isinstance(feats, dict):
        return {}
    return {name: {"dtype": f["dtype"], "shape": list(f.get("shape") or [])} for name, f in feats.items()
            if isinstance(f, dict) and f.get("dtype") in ("video", "image")}


def _numeric_features(info: dict) -> list[str]:
    """meta/info.json's features that may be an action or context: all but cameras, text and LeRobot's
    bookkeeping columns."""
    return [name for name, f in info["features"].items() if isinstance(f, dict)
            and f.get("dtype") not in ("video", "image", "string")
            and name not in (EPISODE_KEY, FRAME_KEY, TASK_KEY, TIME_KEY, "index")]


def lerobot_batches(root: Path, keys: Keys) -> Opened:
    files = lerobot_files(root)
    info_path = root / "meta" / "info.json"
    version, fps, media = "lerobot", None, {}
    if info_path.exists():
        try:
            info = json.loads(info_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f"meta/info.json is not valid JSON ({e})", file="meta/info.json") from None
        if not isinstance(info, dict):
            raise DatasetError("meta/info.json is not a JSON object", file="meta/info.json")
        version = f"lerobot-{info.get('codebase_version', 'unknown')}"
        fps, media = info_fps(info), _media_features(info)
        for col in (keys.action, *keys.context):
            if col in media:  # a v3.0 video was "missing" from the data files, a v2.1 image "a struct"
                raise DatasetError(f"{col!r} is a camera ({media[col]['dtype']} in meta/info.json): the action and "
                                   "context are numbers from the data files; this dataset's are "
                                   f"{_numeric_features(info)}", file="meta/info.json", column=col)
    if not files:
        raise DatasetError(not_a_dataset(root), file=root.name)
    opened = [(f, *parquet_batches(f, keys, str(f.relative_to(root)), describe=i == 0)) for i, f in enumerate(files)]
    features = {**opened[0][1], **media}
    has_task = opened[0][2]
    for f, feats, task, _ in opened[1:]:
        if task != has_task:
            raise DatasetError("some data files have task_index and others do not", file=str(f.relative_to(root)))

    def gen() -> Iterator[Batch]:
        for _, _, _, batches in opened:
            yield from batches

    return Opened(version, features, has_task, fps, gen(), _task_names(root / "meta") if has_task else {}, files)
