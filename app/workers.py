"""Which worker processes are alive: what a job that stays queued needs to say why.

A worker writes its presence row (`models.Worker`) when idle and with each job
heartbeat; one seen within a lease is alive, the same test the queue applies to
the jobs it holds.
"""

from __future__ import annotations

from datetime import timedelta

from sqlalchemy import bindparam, func, select

from .models import Worker

# built once: /healthz runs it on every probe, and building the statement each time cost as much as running it
_COUNT_ALIVE = select(func.count()).select_from(Worker).where(Worker.seen_at >= bindparam("since"))


def _cutoff(db, lease_seconds: float):
    """A worker seen at or after this is alive: by the database's clock, as workers write `seen_at`."""
    return db.now() - timedelta(seconds=lease_seconds)


def alive_since(db, lease_seconds: float):
    return Worker.seen_at >= _cutoff(db, lease_seconds)


def live_kinds(session, db, lease_seconds: float) -> list[list[str]]:
    """The job kinds each live worker process takes."""
    return [kinds or [] for kinds in session.scalars(select(Worker.kinds).where(alive_since(db, lease_seconds)))]


def untaken(live: list[list[str]], kind: str) -> str | None:
    """Why a job of `kind` queued now waits for good: workers are alive, but none takes its kind (workers
    started with --kinds, a plugin in the API's E4P_PLUGINS only, or workers of an older e4p). None where
    one takes it, or where none is alive (the dashboard, /healthz and the CLI say that)."""
    if not live or any(kind in kinds for kinds in live):
        return None
    return (f"none of the {len(live)} live worker processes takes {kind!r} jobs (they take "
            f"{', '.join(sorted({k for ks in live for k in ks}))}): start one that does (e4p worker --kinds {kind}, "
            "or without --kinds), or, for a plugin's kind, give them the server's E4P_PLUGINS")


def count_alive(conn, db, lease_seconds: float) -> int:
    """Alive workers; `conn` is a Connection or a Session of `db`."""
    return conn.execute(_COUNT_ALIVE, {"since": _cutoff(db, lease_seconds)}).scalar_one()


def count_alive_probe(db, lease_seconds: float) -> int:
    """`count_alive` by the database's prepared read: /healthz's probe, on every request."""
    row = db.prepared_read(_COUNT_ALIVE).first(since=_cutoff(db, lease_seconds))
    return next(iter(row.values()))
