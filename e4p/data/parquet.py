"""The Parquet reader: one file of frames in LeRobot's column layout, read a row group at a time."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor, wait
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .batch import (BATCH_ROWS, EPISODE_KEY, FRAME_KEY, MAX_ROW_GROUP_BYTES, TASK_KEY, TIME_KEY, Batch, Keys,
                    likely_bomb)
from .errors import DatasetError

# The threads that read a Parquet file's next row group ahead, shared by every scan. Not a pool
# per file: a scan left half-read (its batches refused) is finalised by the garbage collector in
# whatever thread runs it, and a pool's shutdown there, joining its thread, deadlocked a thread
# that was starting (the collector ran inside threading's own lock).
_PREFETCH = ThreadPoolExecutor(4, thread_name_prefix="parquet-prefetch")
_VALUE_BYTES = {"BOOLEAN": 1, "INT32": 4, "FLOAT": 4, "INT64": 8, "DOUBLE": 8, "INT96": 12}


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


def refuse_lfs_pointer(path: Path, label: str) -> None:
    with open(path, "rb") as f:
        if f.read(len(LFS_POINTER)) == LFS_POINTER:
            raise DatasetError("a Git LFS pointer, not the file it stands for: the dataset was cloned without its "
                               "LFS content; run `git lfs pull` in the clone (or download it with `huggingface-cli "
                               "download --repo-type dataset`) and upload it again", file=label)


def _open_parquet(path: Path, label: str) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as e:
        refuse_lfs_pointer(path, label)
        raise DatasetError(f"not a readable Parquet file ({e})", file=label) from None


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
    if likely_bomb(total, size):
        raise DatasetError(f"{md.num_rows} rows, {total / 2**30:.1f} GiB once decoded from {size} bytes: refusing it "
                           "as a likely decompression bomb", file=label)


def parquet_batches(path: Path, keys: Keys, label: str, *,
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
