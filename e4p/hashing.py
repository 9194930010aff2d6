"""Content digests: the SHA-256 a dataset or checkpoint is stored and checked under."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Callable


def sha256_file(path: str | Path, progress: Callable[[int], object] | None = None) -> str:
    """The file's SHA-256 (hex); `progress` is told the bytes of each block hashed."""
    h = hashlib.sha256()
    # one buffer read into: reading 1 GiB in fresh 1 MiB blocks took 1.0 CPU-second here in a new
    # process (each block's pages faulted in anew), into one buffer 0.25
    buf = memoryview(bytearray(1 << 20))
    with open(path, "rb", buffering=0) as f:
        while n := f.readinto(buf):
            h.update(buf[:n])
            if progress is not None:
                progress(n)
    return h.hexdigest()
