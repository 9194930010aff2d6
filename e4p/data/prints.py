"""Episode prints: what tells one recording's frames from another's, whatever file holds them.

A station that uploads a session's folder, then the week's collection with that session in it,
or one recording both as a LeRobot folder and as the Parquet file exported from it, sends new
bytes that hold frames already stored. Kept twice, an episode counts twice in training, and
can sit on both sides of a held-out split (the classifiers' folds, a run's validation
episodes), where it reads as generalisation. Byte digests cannot see it; these prints can.

An episode's print is a 128-bit BLAKE2b of its length and of CRC-32s of all of its actions, of all
of its context, and of its first and its last frame, as float32, the values every reader hands on (so the
same frames from Parquet, a LeRobot folder or a zarr buffer print alike, however they were
split into batches). The task column is left out: renumbering a file's tasks, or giving a tm
file its task, leaves its recordings what they were. Timestamps and frame numbers are left out
too: they only number the recording.
"""

from __future__ import annotations

import hashlib
import struct
import zlib

import numpy as np

from .batch import Batch
from .chunks import run_bounds


class _Episode:
    # CRCs of the first and last frames, not the frames: a file's episodes are all held until its end
    # (about 300 bytes each this way; the frames themselves, at 14 action and 14 context values, made
    # it 520)
    __slots__ = ("n", "crc_actions", "crc_context", "first", "last")

    def __init__(self, first: int):
        self.n, self.crc_actions, self.crc_context, self.first, self.last = 0, 0, 0, first, first


class EpisodePrints:
    """Prints of a dataset's episodes, fed its batches in order (episodes contiguous, as the
    validator checks). `numbered`: the context's last column is the task index."""

    def __init__(self, numbered: bool):
        self.numbered = numbered
        self._episodes: dict[int, _Episode] = {}

    def update(self, b: Batch) -> None:
        if len(b.episode) == 0:
            return
        # C-contiguous, so that each episode's run of rows is one buffer to the CRC (a copy only of
        # a context whose task column is cut off)
        actions = np.ascontiguousarray(b.actions, np.float32)
        context = np.ascontiguousarray(b.context[:, :-1] if self.numbered else b.context, np.float32)
        bounds = run_bounds(b.episode)
        for e, s, t in zip(b.episode[bounds[:-1]].tolist(), bounds[:-1].tolist(), bounds[1:].tolist()):
            ep = self._episodes.get(e)
            if ep is None:
                ep = self._episodes[e] = _Episode(zlib.crc32(context[s], zlib.crc32(actions[s])))
            ep.n += t - s
            ep.crc_actions = zlib.crc32(actions[s:t], ep.crc_actions)
            ep.crc_context = zlib.crc32(context[s:t], ep.crc_context)
            ep.last = zlib.crc32(context[t - 1], zlib.crc32(actions[t - 1]))

    def digests(self) -> dict[int, str]:
        """Each episode's print (hex), by its episode index in the file."""
        return {e: hashlib.blake2b(struct.pack("<QIIII", ep.n, ep.crc_actions, ep.crc_context, ep.first, ep.last),
                                   digest_size=16).hexdigest() for e, ep in self._episodes.items()}


def repeats(digests: dict[int, str]) -> list[tuple[int, int]]:
    """(episode, the earlier episode of the same file it repeats), in file order."""
    seen: dict[str, int] = {}
    out = []
    for e, d in digests.items():
        if d in seen:
            out.append((e, seen[d]))
        else:
            seen[d] = e
    return out


__all__ = ["EpisodePrints", "repeats"]
