"""Content digests: the SHA-256 a dataset or checkpoint is stored and checked under, and the
checksums a resumable upload's chunks carry."""

from __future__ import annotations

import hashlib
import threading
from pathlib import Path
from typing import Callable

try:
    import google_crc32c
except ImportError:  # a station that installed e4p without its dependencies: its chunks carry SHA-1
    google_crc32c = None

# What a tus chunk's Upload-Checksum may be, the cheapest first: it only has to catch a chunk
# corrupted on its way (the file's SHA-256 checks the whole). SHA-1, the algorithm tus requires,
# costs a core 0.6 s a GiB on each side, 1.2 of the ~7 CPU-seconds a resumable GiB took over
# loopback on two cores; CRC32C (SSE4.2) ~0.07 s, and the GiB went up in 0.91-0.94 of the time
# (docs/benchmarks.md). Its pure-Python fallback runs at MB/s and is not offered.
CHUNK_CHECKSUMS: dict[str, Callable] = {
    **({"crc32c": google_crc32c.Checksum} if google_crc32c and google_crc32c.implementation == "c" else {}),
    "sha1": hashlib.sha1,
}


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
