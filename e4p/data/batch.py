"""What every reader reads into: the project's column keys, batches of frames, what an upload
was found to hold, and the limits on what a reader decodes at a time."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .archive import MAX_COMPRESSION_RATIO

BATCH_ROWS = 65536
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


# A Parquet row group, or a zarr chunk, is decoded whole (the reader holds one and reads the next
# ahead), and compressed constant values take next to no room: 11 MB of Parquet decoded to 0.64 GB,
# so an upload of a few hundred MB could take the API's memory. Real files hold at most ~1M rows a
# group (pyarrow's default), a few hundred MB decoded at most; replay buffers chunk far finer.
MAX_ROW_GROUP_BYTES = 2**29
# what a file or store may decode to, at least, before its compression ratio is held against it
BOMB_FLOOR = 2**30


def likely_bomb(decoded: int, stored: int) -> bool:
    """As for an archive's entries: real data does not compress 200-fold (and zarr chunks never
    written take no room at all)."""
    return decoded > BOMB_FLOOR and decoded > MAX_COMPRESSION_RATIO * stored
