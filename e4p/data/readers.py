"""One reader per upload format, all streaming into the same validated form.

Formats (detected from content, not file names):

- one Parquet file of frames in LeRobot's column layout;
- a LeRobot dataset folder, v2.1 (`data/chunk-XXX/episode_XXXXXX.parquet`) or
  v3.0 (`data/chunk-XXX/file-XXX.parquet`), or a zip/tar of one;
- a diffusion_policy / UMI zarr replay buffer (`data/<key>`, `meta/episode_ends`),
  as a folder or zipped (`dataset.zarr.zip`).

Each format's reader is a module of its own (`parquet`, `lerobot`, `replay_buffer`); every one
yields `Batch`es of at most `BATCH_ROWS` frames (`batch`), so `scan`, here, can validate and
describe a dataset far larger than memory; `read_frames` keeps them.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from ..checks import count
from .archive import DEFAULT_MAX_UNPACKED, archive_kind, unpack
from .batch import EPISODE_KEY, FRAME_KEY, Batch, Keys, Opened
from .chunks import Frames, first_nonfinite_row, run_bounds
from .errors import DatasetError, Stopped
from .lerobot import lerobot_batches
from .normalize import RunningStats
from .parquet import parquet_batches, refuse_lfs_pointer
from .prints import EpisodePrints, repeats
from .rate import FrameRate
from .replay_buffer import is_zarr, zarr_batches

# a description lists this many of a dataset's tasks at most: a language-conditioned dataset may hold
# an instruction per episode, and every listing of the project's datasets carries the list
LISTED_TASKS = 1000
# a dataset most of whose chunks are padded gets a note: its episodes are short for the horizon
PADDED_NOTE = 0.5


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
    # each episode's print (`prints`), by its episode index: what finds its frames in another file.
    # Not part of the stored description: a listing of datasets would carry one per episode
    episode_prints: dict[int, str] = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "episode_prints"}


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
                features, has_task, batches = parquet_batches(path, keys, label)
                yield Opened("parquet", features, has_task, None, batches, parquet_files=[path])
                return
            if archive_kind(path) is None:
                refuse_lfs_pointer(path, label)
                raise DatasetError("not a Parquet file, zip or tar archive", file=label)
            if workdir is not None:
                Path(workdir).mkdir(parents=True, exist_ok=True)
            scratch = Path(tempfile.mkdtemp(prefix="unpack-", dir=workdir))
            root = unpack(path, scratch / "root", max_bytes=max_unpacked_bytes, label=label)
        elif path.is_dir():
            root = path
        else:
            raise DatasetError("no such file or folder", file=str(path))
        if is_zarr(root) or is_zarr(root.parent):
            features, batches = zarr_batches(root if is_zarr(root) else root.parent, keys, label,
                                             max_unpacked_bytes)
            yield Opened("zarr", features, False, None, batches)
        else:
            yield lerobot_batches(root, keys)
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
        prints = EpisodePrints(numbered)
        for b in opened.batches:
            if stop is not None and stop():
                raise Stopped()
            v.check(b)
            prints.update(b)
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
    episode_prints = prints.digests()
    if twice := repeats(episode_prints):
        e, earlier = twice[0]
        f, r = v.first_row[e]
        raise DatasetError(f"episode {e} holds the same frames as episode {earlier}: one recording twice would count "
                           "twice in training, and could sit on both sides of a held-out split; drop one of them",
                           file=f, column=EPISODE_KEY, row=r)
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
               for t in sorted(task_episodes)[:LISTED_TASKS]], n_tasks=len(task_episodes),
        episode_prints=episode_prints)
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
