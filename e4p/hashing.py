"""Content digests: the SHA-256 a dataset or checkpoint is stored and checked under."""

from __future__ import annotations

import hashlib
import threading
from pathlib import Path
from typing import Callable


class Stopped(Exception):
    """A hash given up part way, at the `stop` asked of it."""


def sha256_file(path: str | Path, progress: Callable[[int], object] | None = None, *,
                length: int | None = None, stop: threading.Event | None = None) -> str:
    """The SHA-256 (hex) of the file, or of its first `length` bytes; `progress` is told the bytes of
    each block hashed. `stop`, set from another thread, ends the hash at the next block (Stopped)."""
    h = hashlib.sha256()
    # one buffer read into: reading 1 GiB in fresh 1 MiB blocks took 1.0 CPU-second here in a new
    # process (each block's pages faulted in anew), into one buffer 0.25
    buf = memoryview(bytearray(1 << 20))
    done = 0
    with open(path, "rb", buffering=0) as f:
        while n := f.readinto(buf if length is None else buf[:min(len(buf), length - done)]):
            if stop is not None and stop.is_set():
                raise Stopped(str(path))
            h.update(buf[:n])
            done += n
            if progress is not None:
                progress(n)
    return h.hexdigest()
