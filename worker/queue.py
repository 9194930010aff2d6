"""The durable job queue on the `jobs` table.

Claiming is one UPDATE … RETURNING of the best queued (or lease-expired) row:
inside BEGIN IMMEDIATE on SQLite, which serialises writers, and with the
candidate row picked FOR UPDATE SKIP LOCKED on Postgres, so concurrent workers
never block on, or double-claim, the same row. Every later write by a worker
is conditioned on `worker_id` and `status = 'running'`: once a lease has
expired and another worker holds the job, the first one can no longer finish it.
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import and_, delete, func, or_, select, update
from sqlalchemy.dialects import postgresql, sqlite

from app.db import Database, db_now
from app.models import Job, Run, Worker

# a worker not seen for this long is forgotten (one seen within a lease is alive; app.workers)
FORGET_WORKERS_AFTER = timedelta(days=1)


def end_runs(s, job_ids: list[int], status: str) -> None:
    """A training run ends with its job: one still marked running when its job failed (an error,
    attempts used up, its worker lost) or was cancelled without its handler stopping it (the
    handler marks the runs it finishes itself) is failed or stopped with it, not running forever."""
    if job_ids:
        s.execute(update(Run).where(Run.job_id.in_(job_ids), Run.status == "running")
                  .values(status="stopped" if status == "cancelled" else "failed", finished_at=db_now(s)))


def failed_message(error: str) -> str:
    """What a failed job's message says: why, in the error's first line (its status says that it
    failed). The message is what every list shows (the dashboard's jobs, `e4p jobs`); it kept the
    job's last progress ("claimed", "step 40/2000") or said only "failed", and the reason was in
    `error`, which no list shows."""
    if not error.strip():
        return "no reason given"
    first = error.strip().splitlines()[0]
    # cut at a word, and marked as cut: "… (E4P_DATA_DIR pointing at it; sharing the" read as the whole reason
    return first if len(first) <= MESSAGE_CHARS else first[:MESSAGE_CHARS - 1].rsplit(" ", 1)[0] + "…"


MESSAGE_CHARS = 300  # of a failed job's reason in its message; the whole of it is in `error`


@dataclass
class Claimed:
    id: int
    kind: str
    params: dict
    project_id: int | None
    attempts: int
    max_attempts: int


class Queue:
    def __init__(self, db: Database, lease_seconds: float = 30.0):
        self.db = db
        self.lease = timedelta(seconds=lease_seconds)

    def reap(self) -> int:
        """Settle expired leases that may not be retried: cancelled if cancel
        was asked, failed once attempts are used up. Returns rows changed."""
        with self.db.write() as s:
            now = db_now(s)
            expired = and_(Job.status == "running", Job.lease_expires_at < now,
                           or_(Job.cancel_requested.is_(True), Job.attempts >= Job.max_attempts))
            jobs = s.scalars(select(Job).where(expired)).all()
            for job in jobs:
                job.finished_at, job.worker_id, job.lease_expires_at = now, None, None
                if job.cancel_requested:
                    job.status, job.message = "cancelled", "cancelled (its worker was lost)"
                else:
                    job.status = "failed"
                    job.error = (f"lease expired on attempt {job.attempts} of {job.max_attempts}: the worker "
                                 "stopped heartbeating (killed, or its machine lost); giving up")
                    job.message = failed_message(job.error)
            for status in ("failed", "cancelled"):
                end_runs(s, [j.id for j in jobs if j.status == status], status)
            s.execute(delete(Worker).where(Worker.seen_at < now - FORGET_WORKERS_AFTER))
        return len(jobs)

    def seen(self, worker_id: str, kinds: list[str]) -> None:
        """Say that this worker process is alive and idle (its presence row, written or renewed)."""
        insert = sqlite.insert if self.db.sqlite else postgresql.insert
        with self.db.write() as s:
            now = db_now(s)
            stmt = insert(Worker).values(id=worker_id, host=socket.gethostname()[:255], pid=os.getpid(),
                                         kinds=kinds, job_id=None, started_at=now, seen_at=now)
            s.execute(stmt.on_conflict_do_update(index_elements=[Worker.id], set_={"seen_at": now, "job_id": None}))

    def gone(self, worker_id: str) -> None:
        """Forget a worker process that stopped (or that its supervisor saw die)."""
        with self.db.write() as s:
            s.execute(delete(Worker).where(Worker.id == worker_id))

    def claim(self, worker_id: str, kinds: list[str] | None = None) -> Claimed | None:
        with self.db.write() as s:
            now = db_now(s)
            row = s.execute(self._claim(worker_id, kinds, now)).first()
        return Claimed(*row) if row else None

    def _claim(self, worker_id: str, kinds: list[str] | None, now: datetime):
        ready = or_(and_(Job.status == "queued", Job.cancel_requested.is_(False)),
                    and_(Job.status == "running", Job.lease_expires_at < now, Job.attempts < Job.max_attempts,
                         Job.cancel_requested.is_(False)))
        cond = [ready] + ([Job.kind.in_(kinds)] if kinds else [])
        pick = select(Job.id).where(*cond).order_by(Job.priority.desc(), Job.id).limit(1)
        if not self.db.sqlite:
            pick = pick.with_for_update(skip_locked=True)
        stmt = (update(Job).where(Job.id == pick.scalar_subquery())
                .values(status="running", worker_id=worker_id, attempts=Job.attempts + 1,
                        lease_expires_at=now + self.lease, heartbeat_at=now,
                        started_at=func.coalesce(Job.started_at, now), message="claimed")
                .returning(Job.id, Job.kind, Job.params, Job.project_id, Job.attempts, Job.max_attempts))
        return stmt

    def _mine(self, job_id: int, worker_id: str):
        return and_(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")

    def heartbeat(self, job_id: int, worker_id: str, progress: float | None = None,
                  message: str | None = None) -> tuple[bool, bool]:
        """Renew the lease (and store progress). Returns (still ours, cancel requested)."""
        values: dict = {}
        if progress is not None:
            values["progress"] = max(0.0, min(1.0, float(progress)))
        if message is not None:
            values["message"] = message[:2000]
        with self.db.write() as s:
            now = db_now(s)  # a lease renewed from before a wait for the lock would be short by it
            values.update(lease_expires_at=now + self.lease, heartbeat_at=now)
            row = s.execute(update(Job).where(self._mine(job_id, worker_id)).values(**values)
                            .returning(Job.cancel_requested)).first()
            s.execute(update(Worker).where(Worker.id == worker_id).values(seen_at=now, job_id=job_id))
        return (row is not None, bool(row[0]) if row else False)

    def finish(self, job_id: int, worker_id: str, status: str, *, result: dict | None = None,
               error: str | None = None, message: str | None = None) -> bool:
        values: dict = {"status": status, "lease_expires_at": None}
        if status == "succeeded":
            values["progress"] = 1.0
        if result is not None:
            values["result"] = result
        if error is not None:
            values["error"] = error[:10000]
        if message is not None:
            values["message"] = message[:2000]
        elif status == "failed" and error is not None:
            values["message"] = failed_message(error)
        with self.db.write() as s:
            values["finished_at"] = db_now(s)
            mine = s.execute(update(Job).where(self._mine(job_id, worker_id)).values(**values)).rowcount == 1
            if mine and status in ("failed", "cancelled"):
                end_runs(s, [job_id], status)
            return mine

    def retry(self, job_id: int, worker_id: str, error: str) -> str | None:
        """Put a failed attempt back in the queue (or fail it when attempts are used up). Returns the
        job's status then, "queued" or "failed"; None where the job is not this worker's."""
        with self.db.write() as s:
            job = s.get(Job, job_id)
            if job is None or job.worker_id != worker_id or job.status != "running":
                return None
            job.error = error[:10000]
            if job.attempts >= job.max_attempts:
                job.status, job.finished_at = "failed", self.db.now()
                job.message = failed_message(f"attempt {job.attempts} of {job.max_attempts}: {error}")
                end_runs(s, [job_id], "failed")
            else:
                job.status, job.worker_id, job.lease_expires_at = "queued", None, None
                job.message = f"attempt {job.attempts} failed; queued again"
            return job.status

    def abandon(self, worker_id: str, why: str) -> int:
        """Expire the leases a dead worker process held, so its jobs are claimed
        again (or settled by `reap`) now rather than when the lease runs out.
        The attempt stays spent: the process died with the job."""
        with self.db.write() as s:
            return s.execute(update(Job).where(Job.worker_id == worker_id, Job.status == "running").values(
                lease_expires_at=self.db.now(), message=why[:2000])).rowcount

    def release(self, job_id: int, worker_id: str) -> bool:
        """Give a claim back on shutdown without spending an attempt."""
        with self.db.write() as s:
            return s.execute(update(Job).where(self._mine(job_id, worker_id)).values(
                status="queued", worker_id=None, lease_expires_at=None, attempts=Job.attempts - 1,
                message="released by a stopping worker; queued again")).rowcount == 1
