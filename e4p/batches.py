"""Action chunks as torch tensors on a device, written out a batch at a time.

A job draws batches of chunks by index. Holding the chunks written out, [N, H, d],
took H times the frames' memory on the device (and the normalised copy as much
again on the host); here the device holds the frames, [T, d], and each batch
gathers its chunks' rows from them: the same numbers, 1/H of the memory.
"""

from __future__ import annotations

import numpy as np
import torch

from .data import Chunks


class DeviceChunks:
    """`chunks` on `device`, read from `frames` (by default the chunks' own; pass them
    normalised, row for row, to work in the normalised space)."""

    def __init__(self, chunks: Chunks, frames: np.ndarray | None = None, device=None):
        frames = chunks.frames if frames is None else frames
        if len(frames) != len(chunks.frames):
            raise ValueError(f"{len(frames)} frames for chunks read from {len(chunks.frames)}")
        self.frames = torch.from_numpy(np.ascontiguousarray(frames, np.float32)).to(device)
        self.device = self.frames.device
        self.start = torch.from_numpy(chunks.start).to(self.device)
        self.length = torch.from_numpy(chunks.length).to(self.device)
        self.steps = torch.arange(chunks.horizon, device=self.device)

    def __len__(self) -> int:
        return len(self.start)

    def __getitem__(self, index: torch.Tensor) -> torch.Tensor:
        """The [n, H, d] actions of chunks `index` (a tensor of chunk numbers)."""
        index = index.to(self.device)
        return self.frames[self.start[index, None] + torch.minimum(self.steps, self.length[index, None] - 1)]

    def mask(self, index: torch.Tensor) -> torch.Tensor:
        """[n, H] bool: False where chunk `index`'s step is past its episode's end."""
        return self.steps < self.length[index.to(self.device), None]
