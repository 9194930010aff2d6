"""The in-memory forms every source is turned into: frames, then action chunks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def first_nonfinite_row(x: np.ndarray) -> int | None:
    """The first row of [n, ...] `x` holding a NaN or an infinity, or None. The whole-array test
    comes first: the per-row reduction, needed only to name the row, is ~15× slower."""
    if np.isfinite(x).all():
        return None
    return int(np.flatnonzero(~np.isfinite(x.reshape(len(x), -1)).all(1))[0])


def run_bounds(episode: np.ndarray) -> np.ndarray:
    """Where each run of one episode id starts in `episode` (non-empty), then its length: run i is
    rows bounds[i]:bounds[i + 1]."""
    return np.concatenate([[0], np.flatnonzero(episode[1:] != episode[:-1]) + 1, [len(episode)]])


@dataclass(frozen=True)
class Frames:
    """One dataset as flat per-frame arrays, episodes contiguous and in frame order.

    `context` is the project's context keys concatenated (plus the task index
    when the dataset has one), so every source shares one context layout.
    """

    actions: np.ndarray  # [T, d] float32
    context: np.ndarray  # [T, k] float32
    episode: np.ndarray  # [T] int64, the dataset's episode ids
    frame_index: np.ndarray  # [T] int64

    def __post_init__(self) -> None:
        n = len(self.actions)
        if self.actions.ndim != 2 or self.context.ndim != 2:
            raise ValueError("actions and context must be 2-D [frames, dim]")
        if not (len(self.context) == len(self.episode) == len(self.frame_index) == n):
            raise ValueError("actions, context, episode and frame_index differ in length")

    @property
    def n_frames(self) -> int:
        return len(self.actions)

    def __repr__(self) -> str:
        # the generated repr prints every array: pages of numbers in a notebook for one dataset
        return (f"Frames({self.n_frames} frames in {len(self.episode_ids())} episodes, action_dim "
                f"{self.actions.shape[1]}, context_dim {self.context.shape[1]})")

    @staticmethod
    def concat(parts: list["Frames"]) -> "Frames":
        """Concatenate datasets' frames; episode ids are offset so that they stay distinct
        (as `Chunks.concat` offsets them)."""
        episodes, offset = [], 0
        for p in parts:
            episodes.append(p.episode - p.episode.min() + offset if p.n_frames else p.episode)
            offset = int(episodes[-1].max()) + 1 if p.n_frames else offset
        return Frames(np.concatenate([p.actions for p in parts]), np.concatenate([p.context for p in parts]),
                      np.concatenate(episodes), np.concatenate([p.frame_index for p in parts]))

    def episode_ids(self) -> np.ndarray:
        return np.unique(self.episode)

    def episode_bounds(self) -> list[tuple[int, int, int]]:
        """(episode id, start row, stop row) for each run of one episode."""
        if self.n_frames == 0:
            return []
        bounds = run_bounds(self.episode)
        return [(int(self.episode[s]), int(s), int(e)) for s, e in zip(bounds[:-1], bounds[1:])]


@dataclass(frozen=True)
class Chunks:
    """Action chunks of horizon H, each with the context of its first frame, held as views
    into their frames: chunk n's step h is row `start[n] + min(h, length[n] − 1)` of `frames`.

    A chunk starts at every frame, so its actions written out are H times the frames'
    size (21 GB at H = 50 for bench/upload.py's 1 GiB file); a job gathers them a batch at a time
    instead (`rows`, `take`, `e4p.batches.DeviceChunks`). `length[n]` counts the steps
    inside the chunk's episode; past its end the final action repeats and `mask` is
    False, as LeRobot's `delta_timestamps` loader pads.
    """

    frames: np.ndarray  # [T, d] float32, the actions the chunks are read from
    start: np.ndarray  # [N] int64, each chunk's first row of `frames`
    length: np.ndarray  # [N] int64 in 1..H, its steps before its episode ends
    horizon: int
    context: np.ndarray  # [N, k] float32
    episode: np.ndarray  # [N] int64

    def __post_init__(self) -> None:
        if self.frames.ndim != 2:
            raise ValueError(f"frames must be [T, d], got shape {self.frames.shape}")
        if self.horizon < 1:
            raise ValueError("horizon must be at least 1")
        n = len(self.start)
        if self.length.shape != (n,) or self.context.ndim != 2 or len(self.context) != n or self.episode.shape != (n,):
            raise ValueError(
                f"chunk arrays disagree: start {self.start.shape}, length {self.length.shape}, "
                f"context {self.context.shape}, episode {self.episode.shape}"
            )
        if n and (self.length.min() < 1 or self.length.max() > self.horizon or self.start.min() < 0
                  or (self.start + self.length).max() > len(self.frames)):
            raise ValueError("a chunk's steps run outside its frames, or it has none, or more than the horizon")

    @classmethod
    def from_arrays(cls, actions, context=None, episode=None, mask=None) -> "Chunks":
        """Build chunks from a numpy-like [N, H, d] array of their actions; missing context
        is empty, missing episode ids make every chunk its own episode. A `mask` [N, H] is
        each chunk's valid steps followed by its padding (missing: all valid); a padded
        step reads as the chunk's last valid action, as `make_chunks` pads."""
        actions = np.asarray(actions, dtype=np.float32)
        if actions.ndim != 3:
            raise ValueError(f"actions must be [N, H, d], got shape {actions.shape}")
        n, h, d = actions.shape
        context = np.zeros((n, 0), np.float32) if context is None else np.asarray(context, np.float32)
        if context.ndim == 1:
            context = context[:, None]
        # a lab's own arrays, unlike a dataset the readers checked: a NaN read later as a classifier
        # that diverged "because pm's scale overflows it", or as a policy that diverged in training
        for name, x in (("actions", actions), ("context", context)):
            if (bad := first_nonfinite_row(x)) is not None:
                raise ValueError(f"{name} hold NaN or infinite values, first in chunk {bad} (or values beyond "
                                 "float32's ±3.4e38): the flow path and the diagnostics need finite numbers")
        episode = np.arange(n, dtype=np.int64) if episode is None else np.asarray(episode, np.int64)
        length = np.full(n, h, np.int64)
        if mask is not None:
            mask = np.asarray(mask, bool)
            if mask.shape != (n, h):
                raise ValueError(f"mask must be [N, H] = {(n, h)}, got shape {mask.shape}")
            length = mask.sum(1).astype(np.int64)
            if not (mask == (np.arange(h) < length[:, None])).all():
                raise ValueError("each chunk's mask must be its valid steps, then its padding")
        return cls(np.ascontiguousarray(actions.reshape(n * h, d)), np.arange(n, dtype=np.int64) * h, length, h,
                   context, episode)

    def __len__(self) -> int:
        return len(self.start)

    def __repr__(self) -> str:
        padded = int((self.length < self.horizon).sum())
        return (f"Chunks({len(self)} chunks of horizon {self.horizon} from {len(np.unique(self.episode))} episodes, "
                f"action_dim {self.action_dim}, context_dim {self.context_dim}, {padded} run past their "
                "episode's end)")

    @property
    def action_dim(self) -> int:
        return self.frames.shape[1]

    @property
    def context_dim(self) -> int:
        return self.context.shape[1]

    @property
    def shape(self) -> tuple[int, int, int]:
        """(N, H, d): the chunks' actions as `actions` would write them out."""
        return len(self), self.horizon, self.action_dim

    def rows(self, index=None) -> np.ndarray:
        """[n, H] rows of `frames` that chunks `index` (all by default) read."""
        start, length = (self.start, self.length) if index is None else (self.start[index], self.length[index])
        return start[:, None] + np.minimum(np.arange(self.horizon), length[:, None] - 1)

    def take(self, index) -> np.ndarray:
        """The [n, H, d] actions of chunks `index`, written out."""
        return self.frames[self.rows(np.asarray(index))]

    @property
    def actions(self) -> np.ndarray:
        """All the chunks' actions written out, [N, H, d]: H times the frames' size, so for
        small sets; a job takes what it needs (`take`, `subset`)."""
        return self.frames[self.rows()]

    @property
    def mask(self) -> np.ndarray:
        """[N, H] bool: False where a chunk's step is past its episode's end."""
        return np.arange(self.horizon) < self.length[:, None]

    def first_actions(self) -> np.ndarray:
        """[N, d] each chunk's first action (every frame once, with stride 1)."""
        return self.frames[self.start]

    def step_counts(self) -> np.ndarray:
        """[T] how many chunks' valid steps read each frame: what `actions[mask]` holds of
        each, so statistics over it can be taken from the frames with these weights."""
        n = len(self.frames) + 1
        edges = np.bincount(self.start, minlength=n) - np.bincount(self.start + self.length, minlength=n)
        return np.cumsum(edges[:-1])

    def subset(self, index) -> "Chunks":
        """Chunks `index`, sharing these frames (no copy of them)."""
        index = np.asarray(index)
        return Chunks(self.frames, self.start[index], self.length[index], self.horizon, self.context[index],
                      self.episode[index])

    def select_episodes(self, episode_ids) -> "Chunks":
        return self.subset(np.flatnonzero(np.isin(self.episode, np.asarray(episode_ids))))

    def with_frames(self, frames: np.ndarray) -> "Chunks":
        """The same chunks read from other frames of the same rows (normalised ones, say)."""
        frames = np.asarray(frames, np.float32)
        if frames.shape[0] != self.frames.shape[0]:
            raise ValueError(f"{len(frames)} frames for chunks read from {len(self.frames)}")
        return Chunks(frames, self.start, self.length, self.horizon, self.context, self.episode)

    @staticmethod
    def concat(parts: list["Chunks"]) -> "Chunks":
        """Concatenate chunk sets of one horizon; episode ids are offset so that they stay distinct."""
        if len({p.horizon for p in parts}) > 1:
            raise ValueError(f"chunks of different horizons: {sorted({p.horizon for p in parts})}")
        out, offset, starts, row = [], 0, [], 0
        for p in parts:
            out.append(p.episode - p.episode.min() + offset if len(p) else p.episode)
            offset = (out[-1].max() + 1) if len(p) else offset
            starts.append(p.start + row)
            row += len(p.frames)
        return Chunks(
            np.concatenate([p.frames for p in parts]),
            np.concatenate(starts),
            np.concatenate([p.length for p in parts]),
            parts[0].horizon,
            np.concatenate([p.context for p in parts]),
            np.concatenate(out),
        )


def whole_chunks(chunks: Chunks, name: str) -> Chunks:
    """The chunks whose H steps all lie inside their episode, for a diagnostic to read: one that runs
    past its episode's end repeats the final action, which is neither the source's motion nor what a
    policy trained with the padding masked was taught to output."""
    whole = np.flatnonzero(chunks.length == chunks.horizon)
    if not len(whole):
        raise ValueError(f"no {name} chunk of {chunks.horizon} steps lies inside one episode: its episodes are "
                         "shorter than the action horizon")
    return chunks if len(whole) == len(chunks) else chunks.subset(whole)


def make_chunks(frames: Frames, horizon: int, stride: int = 1) -> Chunks:
    """Chunks starting at every `stride`-th frame of every episode, read from its frames.

    The chunk starting at frame i holds actions i..i+H-1 of the same episode;
    past the episode's end the final action repeats and the mask is False.
    """
    if horizon < 1:
        raise ValueError("horizon must be at least 1")
    if stride < 1:
        raise ValueError("stride must be at least 1")
    starts, lengths = [], []
    for _, lo, hi in frames.episode_bounds():
        begin = np.arange(lo, hi, stride, dtype=np.int64)
        starts.append(begin)
        lengths.append(np.minimum(hi - begin, horizon))
    start = np.concatenate(starts) if starts else np.zeros(0, np.int64)
    length = np.concatenate(lengths) if lengths else np.zeros(0, np.int64)
    actions = np.ascontiguousarray(frames.actions, np.float32)
    return Chunks(actions, start, length, horizon, np.ascontiguousarray(frames.context[start], np.float32),
                  frames.episode[start].astype(np.int64))
