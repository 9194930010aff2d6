"""The in-memory forms every source is turned into: frames, then action chunks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
    """Action chunks of horizon H, each with the context of its first frame.

    `mask[n, h]` is False where the chunk ran past its episode's end and the
    action was padded by repeating the episode's final action, as LeRobot's
    `delta_timestamps` loader does.
    """

    actions: np.ndarray  # [N, H, d] float32
    context: np.ndarray  # [N, k] float32
    episode: np.ndarray  # [N] int64
    mask: np.ndarray  # [N, H] bool

    def __post_init__(self) -> None:
        if self.actions.ndim != 3:
            raise ValueError(f"actions must be [N, H, d], got shape {self.actions.shape}")
        n, h, _ = self.actions.shape
        if self.context.shape[0] != n or self.episode.shape != (n,) or self.mask.shape != (n, h):
            raise ValueError(
                f"chunk arrays disagree: actions {self.actions.shape}, context {self.context.shape}, "
                f"episode {self.episode.shape}, mask {self.mask.shape}"
            )

    @classmethod
    def from_arrays(cls, actions, context=None, episode=None, mask=None) -> "Chunks":
        """Build chunks from numpy-like arrays; missing context is empty, missing
        episode ids make every chunk its own episode, missing mask is all valid."""
        actions = np.asarray(actions, dtype=np.float32)
        n, h = actions.shape[:2]
        context = np.zeros((n, 0), np.float32) if context is None else np.asarray(context, np.float32)
        if context.ndim == 1:
            context = context[:, None]
        episode = np.arange(n, dtype=np.int64) if episode is None else np.asarray(episode, np.int64)
        mask = np.ones((n, h), bool) if mask is None else np.asarray(mask, bool)
        return cls(actions, context, episode, mask)

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def horizon(self) -> int:
        return self.actions.shape[1]

    @property
    def action_dim(self) -> int:
        return self.actions.shape[2]

    @property
    def context_dim(self) -> int:
        return self.context.shape[1]

    def subset(self, index) -> "Chunks":
        index = np.asarray(index)
        return Chunks(self.actions[index], self.context[index], self.episode[index], self.mask[index])

    def select_episodes(self, episode_ids) -> "Chunks":
        return self.subset(np.flatnonzero(np.isin(self.episode, np.asarray(episode_ids))))

    def with_actions(self, actions: np.ndarray) -> "Chunks":
        return Chunks(np.asarray(actions, np.float32), self.context, self.episode, self.mask)

    @staticmethod
    def concat(parts: list["Chunks"]) -> "Chunks":
        """Concatenate chunk sets; episode ids are offset so that they stay distinct."""
        out, offset = [], 0
        for p in parts:
            out.append(p.episode - p.episode.min() + offset if len(p) else p.episode)
            offset = (out[-1].max() + 1) if len(p) else offset
        return Chunks(
            np.concatenate([p.actions for p in parts]),
            np.concatenate([p.context for p in parts]),
            np.concatenate(out),
            np.concatenate([p.mask for p in parts]),
        )


def make_chunks(frames: Frames, horizon: int, stride: int = 1) -> Chunks:
    """Chunks starting at every `stride`-th frame of every episode.

    The chunk starting at frame i holds actions i..i+H-1 of the same episode;
    past the episode's end the final action repeats and the mask is False.
    The chunks are H times the frames' size, so they are written in place, an
    episode at a time: gathered per episode and concatenated, a dataset's
    chunks took 3.2 times their own size at the peak.
    """
    if horizon < 1:
        raise ValueError("horizon must be at least 1")
    bounds = frames.episode_bounds()
    n = sum(len(range(0, stop - start, stride)) for _, start, stop in bounds)
    d, k = frames.actions.shape[1], frames.context.shape[1]
    actions = np.empty((n, horizon, d), np.float32)
    context = np.empty((n, k), np.float32)
    episode = np.empty(n, np.int64)
    mask = np.empty((n, horizon), bool)
    steps = np.arange(horizon)
    at = 0
    for ep, start, stop in bounds:
        length = stop - start
        begin = np.arange(0, length, stride)
        idx = begin[:, None] + steps[None, :]
        rows = slice(at, at + len(begin))
        mask[rows] = idx < length
        actions[rows] = frames.actions[np.minimum(idx, length - 1) + start]
        context[rows] = frames.context[start + begin]
        episode[rows] = ep
        at += len(begin)
    return Chunks(actions, context, episode, mask)
