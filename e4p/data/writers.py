"""Writers for the formats the readers accept, so generated data (tests, the
simulator, benchmarks) reaches e4p through exactly the path a station's does."""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .chunks import Frames

STATE_KEY = "observation.state"


def _vector(x: np.ndarray) -> pa.FixedSizeListArray:
    x = np.ascontiguousarray(x, np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])


def frames_table(frames: Frames, *, fps: float = 30.0, task_index: np.ndarray | None = None,
                 index_offset: int = 0) -> pa.Table:
    """Frames in LeRobot's column layout; the whole context goes in `observation.state`."""
    n = frames.n_frames
    cols = {
        "action": _vector(frames.actions),
        STATE_KEY: _vector(frames.context),
        "timestamp": pa.array((frames.frame_index / fps).astype(np.float32)),
        "frame_index": pa.array(frames.frame_index.astype(np.int64)),
        "episode_index": pa.array(frames.episode.astype(np.int64)),
        "index": pa.array(np.arange(index_offset, index_offset + n, dtype=np.int64)),
    }
    if task_index is not None:
        cols["task_index"] = pa.array(np.asarray(task_index, np.int64))
    return pa.table(cols)


def write_parquet(frames: Frames, path: str | Path, *, row_group_size: int = 65536, **kw) -> Path:
    path = Path(path)
    pq.write_table(frames_table(frames, **kw), path, row_group_size=row_group_size)
    return path


def _info(frames: Frames, fps: float, version: str, n_files: int) -> dict:
    return {
        "codebase_version": version,
        "robot_type": "e4p",
        "fps": fps,
        "total_episodes": len(frames.episode_ids()),
        "total_frames": frames.n_frames,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_path": ("data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet" if version == "v3.0"
                      else "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"),
        "features": {
            "action": {"dtype": "float32", "shape": [frames.actions.shape[1]], "names": None},
            STATE_KEY: {"dtype": "float32", "shape": [frames.context.shape[1]], "names": None},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
        },
    }


def write_lerobot(frames: Frames, root: str | Path, *, version: str = "v3.0", fps: float = 30.0,
                  task: str = "insert the peg", task_id: int = 0, episodes_per_file: int = 50) -> Path:
    """A LeRobot dataset folder, v3.0 (episodes grouped into files) or v2.1 (one file per episode)."""
    if version not in ("v3.0", "v2.1"):
        raise ValueError("version must be 'v3.0' or 'v2.1'")
    root = Path(root)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    bounds = frames.episode_bounds()
    groups = [bounds[i:i + (episodes_per_file if version == "v3.0" else 1)]
              for i in range(0, len(bounds), episodes_per_file if version == "v3.0" else 1)]
    episodes_meta, offset = [], 0
    for gi, group in enumerate(groups):
        lo, hi = group[0][1], group[-1][2]
        part = Frames(frames.actions[lo:hi], frames.context[lo:hi], frames.episode[lo:hi], frames.frame_index[lo:hi])
        if version == "v3.0":
            rel = Path(f"data/chunk-{gi // 1000:03d}/file-{gi % 1000:03d}.parquet")
        else:
            rel = Path(f"data/chunk-{group[0][0] // 1000:03d}/episode_{group[0][0]:06d}.parquet")
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(frames_table(part, fps=fps, task_index=np.full(hi - lo, task_id), index_offset=offset),
                       root / rel)
        offset += hi - lo
        for ep, s, e in group:
            episodes_meta.append({"episode_index": ep, "tasks": [task], "length": e - s,
                                  "data/chunk_index": gi // 1000, "data/file_index": gi % 1000})
    (root / "meta" / "info.json").write_text(json.dumps(_info(frames, fps, version, len(groups)), indent=2))
    if version == "v3.0":
        (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(episodes_meta), root / "meta/episodes/chunk-000/file-000.parquet")
        pq.write_table(pa.table({"task_index": [task_id], "task": [task]}), root / "meta/tasks.parquet")
    else:
        (root / "meta" / "episodes.jsonl").write_text(
            "".join(json.dumps({k: m[k] for k in ("episode_index", "tasks", "length")}) + "\n" for m in episodes_meta))
        (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": task_id, "task": task}) + "\n")
    return root


def zip_folder(folder: str | Path, dest: str | Path, *, top: bool = True, compress: bool = True,
               skip=None) -> Path:
    """Zip a folder, with its name as the top-level entry (as `zip -r` does) unless `top` is False;
    `skip(relative path)` leaves files out.

    The archive depends only on the files' names and bytes (fixed timestamps,
    sorted entries), so zipping the same folder twice gives the same bytes and
    the service recognises a re-upload as the dataset it already has.
    """
    folder, dest = Path(folder), Path(dest)
    with zipfile.ZipFile(dest, "w") as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file() and not (skip and skip(p.relative_to(folder).as_posix())):
                name = (Path(folder.name) / p.relative_to(folder)) if top else p.relative_to(folder)
                info = zipfile.ZipInfo(name.as_posix(), date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
                info.external_attr = 0o644 << 16
                with open(p, "rb") as src, zf.open(info, "w", force_zip64=True) as out:
                    shutil.copyfileobj(src, out, 1 << 20)
    return dest


def write_zarr(frames: Frames, path: str | Path, *, state_key: str = "state", fps: float | None = None) -> Path:
    """A diffusion_policy replay buffer (zarr v2 layout: data/<key>, meta/episode_ends),
    zipped when `path` ends in `.zip` like UMI's `dataset.zarr.zip`; with `fps`, a
    `data/timestamp` array as diffusion_policy's real-robot buffers hold."""
    import zarr

    path = Path(path)
    target = path.with_suffix("") if path.suffix == ".zip" else path
    g = zarr.open_group(str(target), mode="w", zarr_format=2)
    data, meta = g.create_group("data"), g.create_group("meta")
    data.create_array("action", data=np.ascontiguousarray(frames.actions, np.float32))
    data.create_array(state_key, data=np.ascontiguousarray(frames.context, np.float32))
    if fps is not None:
        data.create_array("timestamp", data=frames.frame_index / fps)
    ends = np.asarray([e for _, _, e in frames.episode_bounds()], np.int64)
    meta.create_array("episode_ends", data=ends)
    if path.suffix == ".zip":
        zip_folder(target, path, top=False, compress=False)  # UMI's dataset.zarr.zip stores, no top folder
        shutil.rmtree(target)
    return path
