"""One reader per upload format, all streaming into the same validated form.

Formats (detected from content, not file names):

- one Parquet file of frames in LeRobot's column layout;
- a LeRobot dataset folder, v2.1 (`data/chunk-XXX/episode_XXXXXX.parquet`) or
  v3.0 (`data/chunk-XXX/file-XXX.parquet`), or a zip/tar of one;
- a diffusion_policy / UMI zarr replay buffer (`data/<key>`, `meta/episode_ends`),
  as a folder or zipped (`dataset.zarr.zip`).

Every reader yields `Batch`es of at most `BATCH_ROWS` frames, so `scan` can
validate and describe a dataset far larger than memory; `read_frames` keeps them.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from concurrent.futures import ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..checks import count
from .archive import DEFAULT_MAX_UNPACKED, MAX_COMPRESSION_RATIO, archive_kind, unpack
from .chunks import Frames, first_nonfinite_row, run_bounds
from .errors import DatasetError, Stopped
from .normalize import RunningStats
from .rate import FrameRate, info_fps

BATCH_ROWS = 65536
# a description lists this many of a dataset's tasks at most: a language-conditioned dataset may hold
# an instruction per episode, and every listing of the project's datasets carries the list
LISTED_TASKS = 1000
# a dataset most of whose chunks are padded gets a note: its episodes are short for the horizon
PADDED_NOTE = 0.5
# The threads that read a Parquet file's next row group ahead, shared by every scan. Not a pool
# per file: a scan left half-read (its batches refused) is finalised by the garbage collector in
# whatever thread runs it, and a pool's shutdown there, joining its thread, deadlocked a thread
# that was starting (the collector ran inside threading's own lock).
_PREFETCH = ThreadPoolExecutor(4, thread_name_prefix="parquet-prefetch")
EPISODE_KEY, FRAME_KEY, TASK_KEY, TIME_KEY = "episode_index", "frame_index", "task_index", "timestamp"


@dataclass(frozen=True)
class Keys:
    """Which columns hold the action and the context (the project's settings)."""

    action: str = "action"
    context: tuple[str, ...] = ("observation.state",)

    def __post_init__(self) -> None:
        object.__setattr__(self, "context", tuple(self.context))
        ctx = self.context
        if not self.action or not all(ctx):
            raise ValueError("the action and context column names must not be empty")
        if len(set(ctx)) != len(ctx):
            raise ValueError(f"the context keys {list(ctx)} name a column more than once")
        if self.action in ctx:
            raise ValueError(f"the action column {self.action!r} cannot also be context: the policy and the "
                             "diagnostics would be shown the action they are to predict")
        # task_index joins the context by itself when the data has it; the episode and global
        # frame numbers only name the recording, and would let the source classifier tell pm
        # from pt (and a context swap always differ) by bookkeeping alone
        taken = sorted(set(ctx) & {TASK_KEY, EPISODE_KEY, "index"})
        if taken:
            raise ValueError(f"the context keys cannot include {taken}: task_index is added to the context "
                             "by itself where the data has it, episode_index and index only number the recording")


@dataclass
class Batch:
    actions: np.ndarray  # [n, d]
    context: np.ndarray  # [n, k]
    episode: np.ndarray  # [n]
    frame_index: np.ndarray  # [n]
    file: str
    row0: int  # row of the first frame within `file`
    timestamp: np.ndarray | None = None  # [n] seconds, where the data has them (the frame rate)


@dataclass
class Description:
    format: str
    n_episodes: int
    n_frames: int
    action_dim: int
    context_dim: int
    features: dict
    action_stats: dict
    context_stats: dict
    episode_length: dict
    has_task_index: bool = False
    task_index: int | None = None  # the task given to the file: appended, or its lowest task renumbered to it
    fps: float | None = None  # frames per second (meta/info.json, or the timestamps); None where not known
    notes: list[str] = field(default_factory=list)
    # the tasks the demos show, where the data numbers them: [{"task_index", "task" (LeRobot's
    # name, or None), "episodes"}], after any renumbering; [] for a file without task_index.
    # The first LISTED_TASKS of them, of n_tasks
    tasks: list[dict] = field(default_factory=list)
    n_tasks: int = 0

    def to_dict(self) -> dict:
        return dict(self.__dict__)


# ---------------------------------------------------------------- Parquet

def _refuse_nulls(values: pa.Array, name: str, file: str, row0: int, what: str = "missing value",
                  per_row: int = 1) -> None:
    """A DatasetError naming the row of the first null in `values` (`per_row` of them a row)."""
    if values.null_count:
        bad = int(np.flatnonzero(np.asarray(values.is_null()))[0]) // per_row
        raise DatasetError(what, file=file, column=name, row=row0 + bad)


def _is_number(t: pa.DataType) -> bool:
    return pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t)


def _is_list(t: pa.DataType) -> bool:
    return pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t)


def _column_values(col: pa.ChunkedArray | pa.Array, name: str, file: str, row0: int) -> tuple[pa.Array, int]:
    """A Parquet column's numbers, flat, and how many a row: list columns are vectors, scalars one.
    Refuses nulls, ragged vectors and what is not a number, naming the row."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    _refuse_nulls(col, name, file, row0)
    t = col.type
    if pa.types.is_fixed_size_list(t):
        width = t.list_size
        values = col.flatten()
    elif pa.types.is_list(t) or pa.types.is_large_list(t):
        lengths = np.asarray(col.value_lengths())
        if len(lengths) and (lengths != lengths[0]).any():
            bad = int(np.flatnonzero(lengths != lengths[0])[0])
            raise DatasetError(f"vector of length {lengths[bad]} where earlier rows have {lengths[0]}",
                               file=file, column=name, row=row0 + bad)
        width = int(lengths[0]) if len(lengths) else 0
        values = col.flatten()
    elif _is_number(t):
        width, values = 1, col
    else:
        raise DatasetError(f"column has type {t}; expected numbers or lists of numbers", file=file, column=name)
    _refuse_nulls(values, name, file, row0, "missing value inside a vector", per_row=max(width, 1))
    if not _is_number(values.type):
        nested = (" (a list of lists a frame: flatten each frame's value to one list of numbers before uploading)"
                  if _is_list(values.type) else "")
        raise DatasetError(f"vector elements have type {values.type}; expected numbers{nested}", file=file,
                           column=name)
    return values, width


def _to_matrix(col: pa.ChunkedArray | pa.Array, name: str, file: str, row0: int) -> np.ndarray:
    """A Parquet column as a float [n, dim] matrix: list columns are vectors, scalars dim 1."""
    values, width = _column_values(col, name, file, row0)
    with np.errstate(over="ignore"):  # a value past float32's range becomes inf, which the validator names
        return np.asarray(values.to_numpy(zero_copy_only=False), np.float32).reshape(len(col), width)


def _to_index(col: pa.ChunkedArray | pa.Array, name: str, file: str, row0: int) -> np.ndarray:
    """An index column (episode_index, frame_index) as int64, exactly. Read through float32 as
    the vectors are, ids past 2**24 ran together (episode 16777217 read as 16777216: an id made
    of a recording's time merged the episodes of minutes), and 0.5 read as episode 0."""
    values, width = _column_values(col, name, file, row0)
    if width != 1 and len(values):  # (a vector of one, as info.json's shape [1] says, is the number)
        raise DatasetError(f"holds vectors of {width} values; expected one whole number a row", file=file,
                           column=name)
    if pa.types.is_boolean(values.type):
        raise DatasetError("column has type bool; expected whole numbers", file=file, column=name)
    raw = np.asarray(values.to_numpy(zero_copy_only=False))
    if raw.dtype.kind == "f":
        whole = np.isfinite(raw) & (raw == np.round(raw)) & (np.abs(raw) < 2.0**63)
        if not whole.all():
            bad = int(np.flatnonzero(~whole)[0])
            raise DatasetError(f"{float(raw[bad]):g} is not a whole number: {name} numbers the recording", file=file,
                               column=name, row=row0 + bad)
    return raw.astype(np.int64)


def _dtype(t: pa.DataType) -> str:
    """numpy's name for a number type (float32, as LeRobot's info.json and a zarr store say it;
    Arrow says float), Arrow's for anything else (an image struct, a string)."""
    if pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t):
        return np.dtype(t.to_pandas_dtype()).name
    return str(t)


def _parquet_features(schema: pa.Schema, first: pa.RecordBatch | None) -> dict:
    feats = {}
    for f in schema:
        t = f.type
        if pa.types.is_fixed_size_list(t):
            feats[f.name] = {"dtype": _dtype(t.value_type), "shape": [t.list_size]}
        elif pa.types.is_list(t) or pa.types.is_large_list(t):
            width = len(first.column(f.name)[0]) if first is not None and first.num_rows else None
            feats[f.name] = {"dtype": _dtype(t.value_type), "shape": [width]}
        else:
            feats[f.name] = {"dtype": _dtype(t), "shape": [1]}
    return feats


def _timestamps(col: pa.Array) -> np.ndarray | None:
    """A timestamp column as float64 seconds (float32 would round a wall-clock time to minutes);
    None where it is not a plain number column without gaps."""
    if col.null_count or not (pa.types.is_integer(col.type) or pa.types.is_floating(col.type)):
        return None
    return np.asarray(col.to_numpy(zero_copy_only=False), np.float64)


def _first_row(pf: pq.ParquetFile, label: str) -> pa.RecordBatch | None:
    """The first row of the variable-length list columns (pandas writes vectors so), whose
    width the schema does not state."""
    lists = [f.name for f in pf.schema_arrow if pa.types.is_list(f.type) or pa.types.is_large_list(f.type)]
    try:
        return next(pf.iter_batches(batch_size=1, columns=lists), None) if lists else None
    except (pa.ArrowException, OSError) as e:
        raise DatasetError(f"Parquet data is truncated or corrupt ({e})", file=label, row=0) from None


# what a file holds in a git clone made without Git LFS (a Hugging Face Hub dataset cloned where
# git-lfs is not installed, or with GIT_LFS_SKIP_SMUDGE=1): a few lines naming the content, not it
LFS_POINTER = b"version https://git-lfs.github.com/spec/"


def _lfs_pointer(path: Path, label: str) -> None:
    with open(path, "rb") as f:
        if f.read(len(LFS_POINTER)) == LFS_POINTER:
            raise DatasetError("a Git LFS pointer, not the file it stands for: the dataset was cloned without its "
                               "LFS content; run `git lfs pull` in the clone (or download it with `huggingface-cli "
                               "download --repo-type dataset`) and upload it again", file=label)


def _open_parquet(path: Path, label: str) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as e:
        _lfs_pointer(path, label)
        raise DatasetError(f"not a readable Parquet file ({e})", file=label) from None


# A Parquet row group, or a zarr chunk, is decoded whole (the reader holds one and reads the next
# ahead), and compressed constant values take next to no room: 11 MB of Parquet decoded to 0.64 GB,
# so an upload of a few hundred MB could take the API's memory. Real files hold at most ~1M rows a
# group (pyarrow's default), a few hundred MB decoded at most; replay buffers chunk far finer.
MAX_ROW_GROUP_BYTES = 2**29
# a replay buffer's episodes are read whole (meta/episode_ends); real ones hold thousands
MAX_EPISODES = 10_000_000
# what a file or store may decode to, at least, before its compression ratio is held against it
BOMB_FLOOR = 2**30
_VALUE_BYTES = {"BOOLEAN": 1, "INT32": 4, "FLOAT": 4, "INT64": 8, "DOUBLE": 8, "INT96": 12}


def _likely_bomb(decoded: int, stored: int) -> bool:
    """As for an archive's entries: real data does not compress 200-fold (and zarr chunks never
    written take no room at all)."""
    return decoded > BOMB_FLOOR and decoded > MAX_COMPRESSION_RATIO * stored


def _check_row_groups(pf: pq.ParquetFile, cols: list[str], size: int, label: str) -> None:
    """Refuse a row group whose columns read would decode to more than MAX_ROW_GROUP_BYTES, and a
    file whose would decode to 200 times its `size` (as an archive's entries may not expand), from
    the footer alone: each leaf column chunk counts its values (rows × width for a vector)."""
    md = pf.metadata
    leaves = [i for i in range(md.num_columns)
              if any((path := md.schema.column(i).path) == c or path.startswith(c + ".") for c in cols)]
    total = 0
    for g in range(md.num_row_groups):
        rg = md.row_group(g)
        decoded = sum(rg.column(i).num_values * _VALUE_BYTES.get(rg.column(i).physical_type, 8) for i in leaves)
        if decoded > MAX_ROW_GROUP_BYTES:
            raise DatasetError(f"row group {g} holds {rg.num_rows} rows, {decoded / 2**30:.1f} GiB once decoded, above "
                               f"the {MAX_ROW_GROUP_BYTES / 2**20:.0f} MiB a row group may hold (a file is read a row "
                               "group at a time): write it with smaller row groups, e.g. pyarrow.parquet.write_table("
                               "table, path, row_group_size=100_000)", file=label)
        total += decoded
    if _likely_bomb(total, size):
        raise DatasetError(f"{md.num_rows} rows, {total / 2**30:.1f} GiB once decoded from {size} bytes: refusing it "
                           "as a likely decompression bomb", file=label)


def _parquet_batches(path: Path, keys: Keys, label: str, *,
                     describe: bool = True) -> tuple[dict, bool, Iterator[Batch]]:
    """The file's features (with `describe`), whether it has task_index, and its batches. The file
    is open only while its batches are read: a LeRobot v2.1 folder holds a file per episode,
    more than a process may hold open at once (1024 by default)."""
    with _open_parquet(path, label) as pf:
        schema = pf.schema_arrow
        names = set(schema.names)
        for col in (keys.action, *keys.context, EPISODE_KEY, FRAME_KEY):
            if col not in names:
                raise DatasetError(f"required column is missing; the file has {sorted(names)}", file=label,
                                   column=col)
        has_task, has_time = TASK_KEY in names, TIME_KEY in names
        cols = ([keys.action, *keys.context, EPISODE_KEY, FRAME_KEY] + ([TASK_KEY] if has_task else [])
                + ([TIME_KEY] if has_time else []))
        _check_row_groups(pf, cols, path.stat().st_size, label)
        features = _parquet_features(schema, _first_row(pf, label)) if describe else {}

    def gen() -> Iterator[Batch]:
        row0 = 0
        # One row group at a time (pyarrow's iter_batches kept every decoded batch alive until
        # the file was done: peak memory ≈ file size), the next one read in a thread while this
        # one is checked: decoding, which releases the GIL, is half a scan's time.
        with _open_parquet(path, label) as pf:
            def read(g: int) -> pa.Table | None:
                return pf.read_row_group(g, columns=cols) if g < pf.num_row_groups else None

            coming = None
            try:
                coming = _PREFETCH.submit(read, 0)
                for g in range(pf.num_row_groups):
                    table = coming.result()
                    coming = _PREFETCH.submit(read, g + 1)
                    for rb in table.to_batches(max_chunksize=BATCH_ROWS):
                        n = rb.num_rows
                        acts = _to_matrix(rb.column(keys.action), keys.action, label, row0)
                        ctx = [_to_matrix(rb.column(k), k, label, row0) for k in keys.context]
                        if has_task:
                            ctx.append(_to_matrix(rb.column(TASK_KEY), TASK_KEY, label, row0))
                        context = np.concatenate(ctx, axis=1) if ctx else np.zeros((n, 0), np.float32)
                        ep = _to_index(rb.column(EPISODE_KEY), EPISODE_KEY, label, row0)
                        fr = _to_index(rb.column(FRAME_KEY), FRAME_KEY, label, row0)
                        ts = _timestamps(rb.column(TIME_KEY)) if has_time else None
                        yield Batch(acts, context, ep, fr, label, row0, ts)
                        row0 += n
                    del table
            except (pa.ArrowException, OSError) as e:
                raise DatasetError(f"Parquet data is truncated or corrupt ({e})", file=label, row=row0) from None
            finally:
                if coming is not None:
                    wait([coming])  # never close the file under a read still running

    return features, has_task, gen()


# ---------------------------------------------------------------- LeRobot folder

def _lerobot_files(root: Path) -> list[Path]:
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
    if _is_zarr(root) or _lerobot_files(root):
        return None
    entries = sorted(p.name for p in root.iterdir() if not p.name.startswith((".", "__MACOSX")))
    datasets = [n for n in entries if (root / n / "data").is_dir() or _is_zarr(root / n)]
    if datasets:
        hint = f"it holds the datasets {datasets[:8]}: upload each one on its own"
    elif root.name == "data" or any(n.startswith("chunk-") for n in entries):
        hint = "it looks like a dataset's data/ folder: upload the folder that holds data/ and meta/"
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


@dataclass
class Opened:
    """What `_open_batches` finds in an upload, before any batch is read."""

    format: str
    features: dict
    has_task: bool
    fps: float | None  # the rate the dataset declares (LeRobot's meta/info.json), or None
    batches: Iterator[Batch]
    task_names: dict[int, str] = field(default_factory=dict)
    parquet_files: list[Path] = field(default_factory=list)  # where the task_index column is read from

    def task_values(self) -> list[int]:
        """The task_index values the data holds, read from that column alone (a small part of the
        file) before the batches, so that renumbering knows the lowest."""
        values: set[int] = set()
        for f in self.parquet_files:
            try:
                with pq.ParquetFile(f) as pf:
                    for g in range(pf.num_row_groups):  # a row group at a time, as the batches are read
                        col = pf.read_row_group(g, columns=[TASK_KEY]).column(TASK_KEY)
                        values.update(np.unique(np.asarray(col.drop_null().to_numpy(), np.int64)).tolist())
            except (pa.ArrowException, OSError):
                continue  # unreadable: the batches say where, with the reason
        return sorted(values)


def _lerobot_batches(root: Path, keys: Keys) -> Opened:
    files = _lerobot_files(root)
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
    opened = [(f, *_parquet_batches(f, keys, str(f.relative_to(root)), describe=i == 0)) for i, f in enumerate(files)]
    features = {**opened[0][1], **media}
    has_task = opened[0][2]
    for f, feats, task, _ in opened[1:]:
        if task != has_task:
            raise DatasetError("some data files have task_index and others do not", file=str(f.relative_to(root)))

    def gen() -> Iterator[Batch]:
        for _, _, _, batches in opened:
            yield from batches

    return Opened(version, features, has_task, fps, gen(), _task_names(root / "meta") if has_task else {}, files)


# ---------------------------------------------------------------- zarr replay buffer

def _is_zarr(root: Path) -> bool:
    return any((root / m).exists() for m in (".zgroup", "zarr.json")) and (root / "meta").is_dir()


def _zarr_batches(root: Path, keys: Keys, label: str,
                  max_bytes: int = DEFAULT_MAX_UNPACKED) -> tuple[dict, Iterator[Batch]]:
    import zarr  # imported here: only zarr uploads pay for it

    try:
        # not the consolidated metadata (.zmetadata): it decodes every array's codec, and a
        # UMI store's camera frames need one (imagecodecs' JPEG XL) that only UMI registers
        g = zarr.open_group(str(root), mode="r", use_consolidated=False)
        data, meta = g["data"], g["meta"]
        ends_array = meta["episode_ends"]
    except Exception as e:  # zarr raises many types for a malformed store
        raise DatasetError(f"not a zarr replay buffer with data/ and meta/episode_ends ({e})", file=label) from None
    # a store's arrays declare their shape, and a chunk never written reads as the fill value: a
    # store of 76 KB declared 50M frames and took 1.25 GB to scan, one of a few KB any number
    if ends_array.ndim != 1 or ends_array.shape[0] > MAX_EPISODES:
        raise DatasetError(f"meta/episode_ends has shape {list(ends_array.shape)}: a list of at most {MAX_EPISODES} "
                           "episode ends", file=label, column="episode_ends")
    try:
        ends = np.asarray(ends_array[:], np.int64)
    except Exception as e:
        raise DatasetError(f"cannot read meta/episode_ends ({e})", file=label, column="episode_ends") from None

    # the folder's names, not data.keys() or `in data`, which open arrays (and their codecs)
    have = sorted(p.name for p in (root / "data").iterdir() if p.is_dir())

    def find(key: str):
        # diffusion_policy names keys without LeRobot's "observation." prefix
        for k in (key, key.removeprefix("observation."), key.replace(".", "_")):
            if k in have:
                try:
                    return k, data[k]
                except Exception as e:  # e.g. a codec this machine lacks (numcodecs' UnknownCodecError)
                    raise DatasetError(f"cannot open data/{k} ({e})", file=label, column=key) from None
        raise DatasetError(f"replay buffer has no data/{key}; it has {have}", file=label, column=key)

    arrays = [find(keys.action)] + [find(k) for k in keys.context]
    n = int(ends[-1]) if len(ends) else 0
    # diffusion_policy's and UMI's buffers may hold a time per frame, which gives the frame rate;
    # one that is not that (or cannot be opened) gives none, and is not a reason to refuse the data
    times = None
    if TIME_KEY in have:
        try:
            times = data[TIME_KEY]
        except Exception:
            pass
        if times is not None and (times.ndim != 1 or times.shape[0] != n
                                  or times.chunks[0] * times.dtype.itemsize > MAX_ROW_GROUP_BYTES):
            times = None
    features = {}
    for name, arr in arrays:
        if arr.shape[0] != n:
            raise DatasetError(f"data/{name} has {arr.shape[0]} rows but meta/episode_ends ends at {n}",
                               file=label, column=name)
        chunk = int(np.prod(arr.chunks)) * arr.dtype.itemsize
        if chunk > MAX_ROW_GROUP_BYTES:
            raise DatasetError(f"data/{name} is stored in chunks of {list(arr.chunks)}, {chunk / 2**20:.0f} MiB each "
                               f"once decoded, above the {MAX_ROW_GROUP_BYTES / 2**20:.0f} MiB a chunk may hold (one "
                               "is decoded whole to read any of it): store it in smaller chunks", file=label,
                               column=name)
        features[name] = {"dtype": str(arr.dtype), "shape": list(arr.shape[1:]) or [1]}
    decoded = sum(n * int(np.prod(arr.shape[1:])) * 4 for _, arr in arrays)  # read as float32
    if decoded > max_bytes:
        raise DatasetError(f"the replay buffer declares {n} frames, {decoded / 2**30:.1f} GiB once decoded, above the "
                           f"limit of {max_bytes} bytes", file=label)
    stored = sum(f.stat().st_size for name, _ in arrays for f in (root / "data" / name).rglob("*") if f.is_file())
    if _likely_bomb(decoded, stored):
        raise DatasetError(f"the replay buffer declares {n} frames, {decoded / 2**30:.1f} GiB once decoded, from "
                           f"{stored} bytes of {', '.join('data/' + k for k, _ in arrays)}: refusing it as a likely "
                           "decompression bomb (or a store whose chunks were never written)", file=label)
    if (np.diff(np.concatenate([[0], ends])) <= 0).any():
        raise DatasetError("meta/episode_ends must be strictly increasing", file=label, column="episode_ends")
    starts = np.concatenate([[0], ends[:-1]])

    def gen() -> Iterator[Batch]:
        for lo in range(0, n, BATCH_ROWS):
            hi = min(lo + BATCH_ROWS, n)
            # each batch's episodes and frames from the ends, not arrays of every frame's up front
            rows = np.arange(lo, hi)
            episode = np.searchsorted(ends, rows, side="right")
            frame = rows - starts[episode]
            try:
                with np.errstate(over="ignore"):  # past float32's range: inf, refused by the validator
                    mats = [np.asarray(a[lo:hi], np.float32).reshape(hi - lo, -1) for _, a in arrays]
                ts = np.asarray(times[lo:hi], np.float64) if times is not None else None
            except Exception as e:  # a chunk file missing, truncated or not decodable
                raise DatasetError(f"cannot read rows {lo}–{hi} of the replay buffer ({e})", file=label,
                                   row=lo) from None
            yield Batch(mats[0], np.concatenate(mats[1:], 1) if len(mats) > 1 else np.zeros((hi - lo, 0), np.float32),
                        episode, frame, label, lo, ts)

    return features, gen()


# ---------------------------------------------------------------- dispatch

def _with_task(batches: Iterator[Batch], task_index: int) -> Iterator[Batch]:
    for b in batches:
        b.context = np.concatenate([b.context, np.full((len(b.context), 1), task_index, np.float32)], axis=1)
        yield b


def _renumbered(batches: Iterator[Batch], shift: int) -> Iterator[Batch]:
    """The file's own task_index column moved by `shift` (LeRobot numbers each dataset's tasks
    from 0, so two tasks' datasets arrive both as task 0)."""
    for b in batches:
        b.context[:, -1] += shift
        yield b


@contextmanager
def open_batches(path: str | Path, keys: Keys = Keys(), *, workdir: str | Path | None = None,
                 max_unpacked_bytes: int = DEFAULT_MAX_UNPACKED, label: str | None = None,
                 task_index: int | None = None, default_task_index: int | None = None):
    """Yield what an upload holds (`Opened`: format, features, has_task, fps, batches, task_names)
    for any supported upload; `fps` is the rate the dataset declares (LeRobot's meta/info.json), or None.

    A `task_index` column, when the file has one (`has_task_index`), is the
    context's last value. `task_index`, when given, is the task the file shows:
    a file without the column (a UMI zarr, a bare Parquet) gets it there, so that
    it lines up with a project's LeRobot data, and a file with the column is
    renumbered from it (its lowest task becomes `task_index`, the others keep
    their spacing). `default_task_index` is given only to a file without the
    column. Archives are unpacked (after safety checks) into a
    scratch folder under `workdir`, removed when the block exits. `label` names
    the file in errors (the uploader's file name rather than a temporary one).
    """
    with _open_batches(Path(path), keys, workdir, max_unpacked_bytes, label) as opened:
        if opened.has_task and task_index is not None and (values := opened.task_values()):
            # its lowest task becomes task_index, the others keep their places above it
            shift = task_index - values[0]
            opened.batches = _renumbered(opened.batches, shift)
            opened.task_names = {t + shift: n for t, n in opened.task_names.items()}
        elif not opened.has_task and (fill := default_task_index if task_index is None else task_index) is not None:
            opened.batches = _with_task(opened.batches, fill)
        yield opened


@contextmanager
def _open_batches(path: Path, keys: Keys, workdir, max_unpacked_bytes: int, label: str | None):
    label = label or path.name
    scratch = None
    try:
        if path.is_file():
            with open(path, "rb") as f:
                head = f.read(4)
            if not head:
                raise DatasetError("the file is empty", file=label)
            if head == b"PAR1":
                features, has_task, batches = _parquet_batches(path, keys, label)
                yield Opened("parquet", features, has_task, None, batches, parquet_files=[path])
                return
            if archive_kind(path) is None:
                _lfs_pointer(path, label)
                raise DatasetError("not a Parquet file, zip or tar archive", file=label)
            if workdir is not None:
                Path(workdir).mkdir(parents=True, exist_ok=True)
            scratch = Path(tempfile.mkdtemp(prefix="unpack-", dir=workdir))
            root = unpack(path, scratch / "root", max_bytes=max_unpacked_bytes, label=label)
        elif path.is_dir():
            root = path
        else:
            raise DatasetError("no such file or folder", file=str(path))
        if _is_zarr(root) or _is_zarr(root.parent):
            features, batches = _zarr_batches(root if _is_zarr(root) else root.parent, keys, label,
                                              max_unpacked_bytes)
            yield Opened("zarr", features, False, None, batches)
        else:
            yield _lerobot_batches(root, keys)
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


class _Validator:
    """Checks the rules every upload must meet, one batch at a time."""

    def __init__(self, keys: Keys):
        self.keys = keys
        self.dims: tuple[int, int] | None = None
        self.seen: set[int] = set()
        self.cur: tuple[int, int] | None = None  # (episode, last frame index)
        self.lengths: dict[int, int] = {}
        self.first_row: dict[int, tuple[str, int]] = {}
        self.n_frames = 0

    def check(self, b: Batch) -> None:
        dims = (b.actions.shape[1], b.context.shape[1])
        if self.dims is None:
            if dims[0] == 0:
                raise DatasetError("action vectors are empty", file=b.file, column=self.keys.action, row=b.row0)
            self.dims = dims
        elif dims != self.dims:
            raise DatasetError(f"action/context width {dims} differs from earlier rows {self.dims}",
                               file=b.file, row=b.row0)
        for arr, col in ((b.actions, self.keys.action), (b.context, ",".join(self.keys.context) or "context")):
            if (bad := first_nonfinite_row(arr)) is not None:
                # 1e300 is finite, but not in float32, which the values are read in: it read as "NaN or infinite"
                raise DatasetError("value is NaN or infinite, or beyond float32's ±3.4e38 (the values are read as "
                                   "float32)", file=b.file, column=col, row=b.row0 + bad)
        self._check_order(b)
        self.n_frames += len(b.actions)

    def _check_order(self, b: Batch) -> None:
        ep, fr = b.episode, b.frame_index
        if len(ep) == 0:
            return
        prev_ep = np.concatenate([[self.cur[0] if self.cur else ep[0] - 1], ep[:-1]])
        prev_fr = np.concatenate([[self.cur[1] if self.cur else 0], fr[:-1]])
        same = ep == prev_ep
        gap = same & (fr != prev_fr + 1)
        if gap.any():
            i = int(np.flatnonzero(gap)[0])
            raise DatasetError(f"frame gap in episode {ep[i]}: frame {fr[i]} follows frame {prev_fr[i]}",
                               file=b.file, column=FRAME_KEY, row=b.row0 + i)
        # the batch as runs of one episode; a run that starts a new episode must not revisit one
        starts = np.flatnonzero(~same)
        for i in starts.tolist():
            e = int(ep[i])
            if e in self.seen:
                raise DatasetError(f"episode {e} continues after other episodes; frames of one episode must be "
                                   "contiguous", file=b.file, column=EPISODE_KEY, row=b.row0 + i)
            self.seen.add(e)
            self.first_row[e] = (b.file, b.row0 + i)
        bounds = run_bounds(ep)
        for e, n in zip(ep[bounds[:-1]].tolist(), np.diff(bounds).tolist()):
            self.lengths[e] = self.lengths.get(e, 0) + n
        self.cur = (int(ep[-1]), int(fr[-1]))

    def finish(self, horizon: int) -> None:
        if self.n_frames == 0:
            raise DatasetError("the dataset has no frames")
        for e, n in self.lengths.items():
            if n < horizon:
                f, r = self.first_row[e]
                raise DatasetError(f"episode {e} has {n} frames, fewer than one action chunk of {horizon}",
                                   file=f, column=EPISODE_KEY, row=r)


def scan(path: str | Path, keys: Keys = Keys(), *, horizon: int = 1, collect: bool = False,
         workdir: str | Path | None = None, max_unpacked_bytes: int = DEFAULT_MAX_UNPACKED,
         label: str | None = None, task_index: int | None = None,
         default_task_index: int | None = None,
         stop: Callable[[], bool] | None = None) -> tuple[Description, Frames | None]:
    """Validate a dataset and describe it, streaming; with `collect`, also return its frames.

    `task_index` is the task the file shows, `default_task_index` that of a file
    without a task_index column (`open_batches`); the description's `task_index`
    is the one applied, if any. Raises `DatasetError`
    naming the file, column and row of the first problem. `stop` is asked before
    each batch; when it says True the scan raises `Stopped` (an upload whose hash,
    computed beside the scan, shows it a duplicate).
    """
    count("horizon", horizon, 1, "frames")  # 2.5 was taken
    for name, value in (("task_index", task_index), ("default_task_index", default_task_index)):
        if value is not None:
            count(name, value, 0)  # -1 went into every context as the task
    v = _Validator(keys)
    act_stats = ctx_stats = None
    kept: list[Batch] = []
    rate, timed = FrameRate(), True  # timed: every batch so far came with timestamps
    task_episodes: dict[int, set[int]] = {}  # task_index → the episodes that show it
    with open_batches(path, keys, workdir=workdir, max_unpacked_bytes=max_unpacked_bytes, label=label,
                      task_index=task_index, default_task_index=default_task_index) as opened:
        fmt, feats, task, fps = opened.format, opened.features, opened.has_task, opened.fps
        applied = task_index if task_index is not None or task else default_task_index
        numbered = task or applied is not None  # the context's last value is a task
        for b in opened.batches:
            if stop is not None and stop():
                raise Stopped()
            v.check(b)
            if numbered and len(b.episode):
                starts = run_bounds(b.episode)[:-1]  # an episode's task is its first frame's
                for t, e in zip(b.context[starts, -1].astype(np.int64).tolist(), b.episode[starts].tolist()):
                    task_episodes.setdefault(t, set()).add(e)
            if b.timestamp is None:
                timed = False
            elif timed and fps is None:  # a declared rate is not second-guessed
                rate.update(b.episode, b.timestamp)
            if act_stats is None:
                act_stats, ctx_stats = RunningStats(b.actions.shape[1]), RunningStats(b.context.shape[1])
            act_stats.update(b.actions)
            ctx_stats.update(b.context)
            if collect:
                kept.append(b)
    v.finish(horizon)
    notes = []
    if fps is None and timed:
        fps, why = rate.fps()
        notes += [why] if why else []
    lengths = np.asarray(list(v.lengths.values()))
    # every episode's last H − 1 chunks run past its end, padded with its final action
    padded = len(lengths) * (horizon - 1) / v.n_frames
    if padded > PADDED_NOTE:
        notes.append(f"{padded:.0%} of this dataset's action chunks run past their episode's end (padded with its "
                     f"last action): its episodes average {lengths.mean():.0f} frames against chunks of {horizon}, "
                     f"and t_pm and t_tm are read from the {1 - padded:.0%} inside them")
    ctx_summary = ctx_stats.summary()
    if ctx_summary["min"] == ctx_summary["max"]:
        # said at upload: a pt dataset like it gave no word until diagnose_tm was asked for, and
        # auto_diagnose never queued it (worker.kinds refuses such a probe)
        what = (f"its context ({', '.join(keys.context)}) is the same in every frame: a policy trained on it cannot "
                "tell one episode from another by it" if v.dims[1]
                else "it has no context (no context columns are read)")
        notes.append(f"{what}, and t_tm cannot be read from pt data like it (the reliance probe swaps contexts "
                     "between episodes)")
    desc = Description(
        format=fmt, n_episodes=len(v.lengths), n_frames=v.n_frames, action_dim=v.dims[0], context_dim=v.dims[1],
        features=feats, action_stats=act_stats.summary(), context_stats=ctx_summary,
        episode_length={"min": int(lengths.min()), "max": int(lengths.max()), "mean": float(lengths.mean())},
        has_task_index=numbered, task_index=applied, fps=fps, notes=notes,
        tasks=[{"task_index": t, "task": opened.task_names.get(t), "episodes": len(task_episodes[t])}
               for t in sorted(task_episodes)[:LISTED_TASKS]], n_tasks=len(task_episodes))
    frames = None
    if collect:
        frames = Frames(np.concatenate([b.actions for b in kept]), np.concatenate([b.context for b in kept]),
                        np.concatenate([b.episode for b in kept]), np.concatenate([b.frame_index for b in kept]))
    return desc, frames


def read_frames(path: str | Path, keys: Keys = Keys(), *, horizon: int = 1, **kw) -> Frames:
    """Validated frames of one dataset (any supported format)."""
    return scan(path, keys, horizon=horizon, collect=True, **kw)[1]


def read_chunks(paths: str | Path | Sequence[str | Path], keys: Keys, horizon: int, *,
                task_index: Sequence[int | None] | None = None, **kw):
    """Chunks of several datasets of one source (or of one, given its path alone), episode ids kept
    distinct across them; `task_index[i]`, when not None, is the task `paths[i]` shows (`open_batches`)."""
    from .chunks import make_chunks

    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]  # one dataset: a string's characters were read as paths, "/" first
    paths = list(paths)
    if not paths:
        raise ValueError("read_chunks needs the path of at least one dataset")
    tasks = list(task_index) if task_index is not None else [None] * len(paths)
    if len(tasks) != len(paths):
        raise ValueError(f"{len(paths)} paths but {len(tasks)} task indices")
    # the frames joined, then chunked once (each chunk a view of its rows)
    return make_chunks(Frames.concat([read_frames(p, keys, horizon=horizon, task_index=t, **kw)
                                      for p, t in zip(paths, tasks)]), horizon)
