"""What a handler sees of its job: params, progress reporting, cancellation."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from app.db import Database
from app.settings import Settings

from .processes import scratch_folder


class Stop(Exception):
    """Raised by `JobContext.check()` when the job must stop (cancel or shutdown)."""


@dataclass
class JobContext:
    job_id: int
    kind: str
    params: dict
    project_id: int | None
    attempt: int
    settings: Settings
    db: Database
    cancel: threading.Event = field(default_factory=threading.Event)
    shutdown: threading.Event = field(default_factory=threading.Event)
    lost: threading.Event = field(default_factory=threading.Event)  # lease taken by another worker
    _progress: tuple[float, str] | None = None
    _last_message: str | None = None  # the latest, written or not: the finished job's message
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def progress(self, fraction: float, message: str) -> None:
        """Record progress; the heartbeat thread writes the latest value every few seconds."""
        with self._lock:
            self._progress = (fraction, message)
            self._last_message = message

    def take_progress(self) -> tuple[float, str] | None:
        with self._lock:
            p, self._progress = self._progress, None
            return p

    def final_message(self) -> str:
        """What a finished job says: its last progress message ("t_tm = 0.27 [...]", "step 500/500, loss
        0.17"), whether or not a heartbeat wrote it already, else "done"."""
        with self._lock:
            return self._last_message or "done"

    @property
    def stopping(self) -> bool:
        return self.cancel.is_set() or self.shutdown.is_set() or self.lost.is_set()

    def check(self) -> None:
        if self.stopping:
            raise Stop()

    @property
    def scratch(self) -> Path:
        """This job process's scratch folder (where it unpacks an archive to read it)."""
        return scratch_folder(self.settings.scratch_dir)


class Heartbeat(threading.Thread):
    """Renews the lease, flushes progress and watches for cancel, every `interval` s."""

    def __init__(self, queue, ctx: JobContext, worker_id: str, interval: float):
        super().__init__(daemon=True, name=f"heartbeat-{ctx.job_id}")
        self.queue, self.ctx, self.worker_id, self.interval = queue, ctx, worker_id, interval
        self.done = threading.Event()

    def beat(self) -> None:
        p = self.ctx.take_progress()
        ours, cancel = self.queue.heartbeat(self.ctx.job_id, self.worker_id, *(p or (None, None)))
        if not ours:
            self.ctx.lost.set()
        if cancel:
            self.ctx.cancel.set()

    def run(self) -> None:
        while not self.done.wait(self.interval):
            try:
                self.beat()
            except Exception:  # a transient database error must not kill the heartbeat
                time.sleep(self.interval)
