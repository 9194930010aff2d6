"""The content-addressed blob store and the streaming of request bodies into it.

A body streams into a temporary file under `tmp/` while its SHA-256 is
computed, is fsynced, validated by the caller, and only then renamed to
`blobs/sha256/ab/<digest>`. A rename within one file system is atomic, so a
blob is either absent or complete; whatever is left in `tmp/` after a crash is
removed at the next start.
"""

from __future__ import annotations

import hashlib
import os
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import AsyncIterator

from .settings import Settings


class BodyTooLarge(Exception):
    pass


@dataclass
class Received:
    path: Path
    sha256: str
    size: int


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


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
        """Stream `chunks` to a new temp file, hashing as it goes; raises
        BodyTooLarge past `limit` bytes. The temp file is removed on any error."""
        path = self.new_temp()
        h, size = hashlib.sha256(), 0
        try:
            with open(path, "wb") as f:
                async for chunk in chunks:
                    size += len(chunk)
                    if size > limit:
                        raise BodyTooLarge(size)
                    h.update(chunk)
                    f.write(chunk)
                f.flush()
                os.fsync(f.fileno())
        except BaseException:
            path.unlink(missing_ok=True)
            raise
        return Received(path, h.hexdigest(), size)

    def commit(self, temp: Path, sha256: str) -> Path:
        """Move a validated temp file into the store (a no-op if the blob exists)."""
        dest = self.path_for(sha256)
        if dest.exists():
            temp.unlink(missing_ok=True)
            return dest
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(temp, dest)
        _fsync_dir(dest.parent)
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
