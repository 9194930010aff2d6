"""The diffusion_policy / UMI zarr replay buffer reader (`data/<key>` arrays, time first, and
`meta/episode_ends`), as a folder or zipped (`dataset.zarr.zip`)."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from .archive import DEFAULT_MAX_UNPACKED
from .batch import BATCH_ROWS, MAX_ROW_GROUP_BYTES, TIME_KEY, Batch, Keys, likely_bomb
from .errors import DatasetError

# a replay buffer's episodes are read whole (meta/episode_ends); real ones hold thousands
MAX_EPISODES = 10_000_000


def is_zarr(root: Path) -> bool:
    return any((root / m).exists() for m in (".zgroup", "zarr.json")) and (root / "meta").is_dir()


def zarr_batches(root: Path, keys: Keys, label: str,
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
    if likely_bomb(decoded, stored):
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
