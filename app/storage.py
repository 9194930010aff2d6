"""The content-addressed blob store and the streaming of request bodies into it.

A body streams into a temporary file under `tmp/` while its SHA-256 is
computed (`Hashing`, a step behind the writer), is validated by the caller,
and only then fsynced and renamed to `blobs/sha256/ab/<digest>`. A rename
within one file system is atomic, so a blob is either absent or complete;
whatever is left in `tmp/` after a crash is removed at the next start.
"""

from __future__ import annotations

import asyncio
import hashlib
import os
import threading
import uuid
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import AsyncIterator, Callable

from .settings import Settings


class BodyTooLarge(Exception):
    pass


class Hashing:
    """The SHA-256 of a file, computed in a thread of its own while the caller goes on.

    With `following`, the file is still being written: the thread hashes what
    `wrote(n)` has reported and waits for more until `finish()`, reading back from
    the page cache. An upload's hash then no longer holds its body back (SHA-256
    runs at 0.15–1.3 GB/s on one core, by whether the CPU has SHA instructions, and
    the body arrives at up to 1 GB/s), and it can go on beside the validating read.
    `cancel()` stops it where its answer is no longer wanted (a bad file, an error).
    """

    _BLOCK = 1 << 20

    def __init__(self, path: Path, *, following: bool = False, known: str | None = None):
        """`known`: the digest, computed already (`FollowedDigests`): nothing is read."""
        self._path, self._h = path, hashlib.sha256()
        self._lock = threading.Condition()
        self._written, self._finished, self._cancelled = 0, not following, False
        self._future: Future[str] = Future()
        if known is not None:
            self._future.set_result(known)
            return
        if not following:
            self._written = os.stat(path).st_size
        threading.Thread(target=self._run, name="upload-hash", daemon=True).start()

    def wrote(self, n: int) -> None:
        with self._lock:
            self._written += n
            self._lock.notify()

    def finish(self) -> None:
        """The file is complete: hash to its end."""
        with self._lock:
            self._finished = True
            self._lock.notify()

    def cancel(self) -> None:
        with self._lock:
            self._cancelled = True
            self._lock.notify()

    def done(self) -> bool:
        return self._future.done()

    def result(self) -> str:
        """The hex digest, once the file is hashed to its end (raises what the hashing raised)."""
        return self._future.result()

    def _run(self) -> None:
        try:
            buf = bytearray(self._BLOCK)  # one buffer, as e4p.hashing reads: fresh blocks page-fault anew
            view = memoryview(buf)
            with open(self._path, "rb", buffering=0) as f:
                pos = 0
                while True:
                    with self._lock:
                        while pos == self._written and not self._finished and not self._cancelled:
                            self._lock.wait()
                        if self._cancelled:
                            raise OSError(f"hashing of {self._path.name} was cancelled")
                        end, last = self._written, self._finished
                    while pos < end and not self._cancelled:
                        n = f.readinto(view[:min(self._BLOCK, end - pos)])
                        if not n:
                            raise OSError(f"{self._path.name} ended at byte {pos}, before the {end} written")
                        self._h.update(view[:n])  # releases the GIL
                        pos += n
                    if last and pos == end:
                        break
            self._future.set_result(self._h.hexdigest())
        except BaseException as e:  # noqa: BLE001 - handed to whoever waits on result()
            self._future.set_exception(e)


class FollowedDigests:
    """The SHA-256 of each open tus upload's bytes so far, extended by every chunk as it is
    written, so that the last PATCH need not read the whole file back to hash it before its
    answer (~0.7 s a GiB on one core with SHA instructions, ~5 s without).

    A digest is only ever that of the part file as this process last left it: a chunk is
    hashed into a copy of the digest at its start, kept once the chunk is accepted, and the
    file's inode, size and mtime are noted then. A part file another writer has touched
    since (another server process took a chunk), one a cut-off chunk left bytes in, or a
    digest this process never had (a restart, one evicted past `most`), gives None: the
    caller hashes the file as before.
    """

    def __init__(self, most: int = 4096):
        self._most = most
        self._kept: dict[str, tuple[tuple, object]] = {}  # upload id → (the file's stat, its digest)
        self._lock = threading.Lock()

    @staticmethod
    def _stat(file: int | Path) -> tuple:
        st = os.stat(file)  # an open descriptor, or a path
        return st.st_ino, st.st_size, st.st_mtime_ns

    def extend(self, upload_id: str, fd: int):
        """The hash a chunk appended to the open part file `fd` updates: a fresh one for an empty
        file, a copy of its digest for one this process left as it is; None otherwise."""
        stat = self._stat(fd)
        if stat[1] == 0:
            return hashlib.sha256()
        with self._lock:
            kept = self._kept.get(upload_id)
        return kept[1].copy() if kept is not None and kept[0] == stat else None

    def keep(self, upload_id: str, fd: int, h) -> None:
        """`h` is the digest of the part file `fd` now (its chunk accepted and fsynced)."""
        with self._lock:
            self._kept.pop(upload_id, None)
            self._kept[upload_id] = (self._stat(fd), h)  # last in the dict's order: evicted last
            while len(self._kept) > self._most:
                del self._kept[next(iter(self._kept))]

    def restore(self, upload_id: str, fd: int) -> None:
        """The part file `fd` is cut back to the size its digest was kept at (a chunk dropped
        whole): its bytes are those the digest took in, so it is noted as it is now."""
        stat = self._stat(fd)
        with self._lock:
            kept = self._kept.get(upload_id)
            if kept is not None and kept[0][:2] == stat[:2]:  # the same file at the same size
                self._kept[upload_id] = (stat, kept[1])

    def drop(self, upload_id: str) -> None:
        with self._lock:
            self._kept.pop(upload_id, None)

    def take(self, upload_id: str, path: Path) -> str | None:
        """The hex digest of the complete part file at `path`, if kept for it as it is; forgotten."""
        with self._lock:
            kept = self._kept.pop(upload_id, None)
        return kept[1].hexdigest() if kept is not None and self._stat(path) == kept[0] else None


@dataclass
class Received:
    path: Path
    digest: Hashing  # its SHA-256, finishing in the background
    size: int


def fsync_file(path: Path) -> None:
    """Flush a file (or folder) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# Threads for the blocking file work of uploads (writing, hashing, fsync): a few
# uploads at a time get two or three each, apart from the request threadpool.
_IO = ThreadPoolExecutor(8, thread_name_prefix="upload-io")
_BATCH_BYTES = 4 << 20


def _update_all(h, parts: list[bytes]) -> None:
    for p in parts:
        h.update(p)


def _write(f, parts: list[bytes], wrote: Callable[[int], None] | None) -> None:
    f.writelines(parts)
    if wrote is not None:
        f.flush()  # in the file, so a reader of it sees every byte reported
        wrote(sum(map(len, parts)))


async def write_stream(f, chunks: AsyncIterator[bytes], limit: int, hashes: tuple = (),
                       wrote: Callable[[int], None] | None = None) -> int:
    """Write `chunks` to the open file `f` at its position, updating each of `hashes`
    and reporting each batch written to `wrote`; returns the bytes written.
    Raises BodyTooLarge past `limit` bytes, before writing the chunk that crosses
    it; on any error what was handed to the threads is written before it
    propagates, so the file ends on a chunk boundary.

    The event loop only gathers the body: each 4 MiB of it is written (and hashed
    by each of `hashes`) in threads while the loop gathers the next (both release the GIL),
    so receiving, hashing and the copy into the page cache overlap. A write on the
    loop blocked it for ~1 ms per MiB and halved the ingest rate.
    """
    size, batch, batch_bytes, in_flight = 0, [], 0, []

    def hand_off(parts: list[bytes]) -> list[Future]:
        return [_IO.submit(_write, f, parts, wrote)] + [_IO.submit(_update_all, h, parts) for h in hashes]

    async def settle() -> None:
        # one batch in flight at a time: writes stay in order, memory stays ~2 batches
        await asyncio.gather(*map(asyncio.wrap_future, in_flight))

    try:
        async for chunk in chunks:
            if size + len(chunk) > limit:
                raise BodyTooLarge(size + len(chunk))
            size += len(chunk)
            batch.append(chunk)
            batch_bytes += len(chunk)
            if batch_bytes >= _BATCH_BYTES:
                await settle()
                in_flight, batch, batch_bytes = hand_off(batch), [], 0
        await settle()
        in_flight = hand_off(batch)
        await settle()
    finally:
        wait(in_flight)  # never close the file under a thread still writing it (cancellation included)
    return size


def upload_part(settings: Settings, upload_id: str) -> Path:
    """Where an open tus upload's bytes so far are kept."""
    return settings.uploads_dir / f"{upload_id}.part"


def run_folder(settings: Settings, run_id: int) -> Path:
    """A training run's own folder: its resumable checkpoint and logs (the worker writes it, a
    run's or its project's deletion removes it)."""
    return settings.runs_dir / str(run_id)


# what to do when a process's data folder lacks the files its database lists
SHARED_DATA_FOLDER = ("Every process of one service reads the same data folder: a worker or server on another host "
                      "needs the API's data folder mounted (shared storage, e.g. NFS) and E4P_DATA_DIR pointing at "
                      "it; sharing the database is not enough.")


def not_in_data_folder(what: str, who: str, settings: Settings) -> str:
    """What a `who` (worker, server) says when `what` (a dataset's file) is missing from its data folder."""
    return (f"{what} is not in this {who}'s data folder ({settings.data_dir}), though the database lists it. "
            f"{SHARED_DATA_FOLDER}")


class BlobStore:
    def __init__(self, settings: Settings):
        self.root = settings.blobs_dir / "sha256"
        self.tmp = settings.tmp_dir
        self.root.mkdir(parents=True, exist_ok=True)
        self.tmp.mkdir(parents=True, exist_ok=True)

    def path_for(self, sha256: str) -> Path:
        return self.root / sha256[:2] / sha256

    def new_temp(self) -> Path:
        return self.tmp / f"upload-{uuid.uuid4().hex}.part"

    async def receive(self, chunks: AsyncIterator[bytes], limit: int) -> Received:
        """Stream `chunks` to a new temp file, its hash following the writes
        (`Received.digest` may still be finishing when this returns); raises
        BodyTooLarge past `limit` bytes. The temp file is removed on any error.
        The file is not fsynced here: `commit` does that before the rename."""
        path = self.new_temp()
        with open(path, "wb") as f:
            digest = Hashing(path, following=True)
            try:
                size = await write_stream(f, chunks, limit, wrote=digest.wrote)
            except BaseException:
                digest.cancel()
                path.unlink(missing_ok=True)
                raise
        digest.finish()
        return Received(path, digest, size)

    def flush_soon(self, temp: Path) -> Future:
        """Start flushing a temp file to disk in the background, so `commit`'s fsync finds
        little left to write; run it beside validation, which reads from the page cache."""
        return _IO.submit(fsync_file, temp)

    def commit(self, temp: Path, sha256: str) -> Path:
        """Move a validated temp file into the store (a no-op if the blob exists):
        fsync the file, rename it, fsync the folder, so a blob is complete or absent."""
        fsync_file(temp)
        return self.place(temp, sha256)

    def place(self, temp: Path, sha256: str) -> Path:
        """`commit` of a temp file already fsynced: quick, so it can run inside the
        write transaction that records the blob (see `ingest`)."""
        dest = self.path_for(sha256)
        if dest.exists():
            temp.unlink(missing_ok=True)
            return dest
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(temp, dest)
        fsync_file(dest.parent)
        return dest

    def delete(self, sha256: str) -> None:
        self.path_for(sha256).unlink(missing_ok=True)

    def clean_tmp(self) -> int:
        """Remove everything a crashed upload or unpack left in tmp/."""
        import shutil

        n = 0
        for p in self.tmp.iterdir():
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            n += 1
        return n

    def orphans(self, known: set[str]) -> list[Path]:
        return [p for p in self.root.glob("*/*") if p.name not in known]
