"""Engines and sessions for SQLite (embedded default) and PostgreSQL.

SQLite runs in WAL mode so readers never wait for the writer, with a busy
timeout, and every *write* transaction starts with BEGIN IMMEDIATE: a deferred
transaction that reads and then tries to write can fail with "database is
locked" without waiting, which is exactly the race between workers claiming
jobs. Reads use a second engine with ordinary deferred transactions.
"""

from __future__ import annotations

import asyncio
import hashlib
import threading
import time
from contextlib import contextmanager
from datetime import datetime, timedelta
from functools import lru_cache
from typing import Iterator

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from .finite import dumps as finite_dumps
from .models import utcnow
from .settings import Settings, get_settings


# how often Database.now reads the database's clock again (a host's clock drifts slowly, or jumps when
# NTP steps it: a minute bounds how long a jump goes unnoticed)
CLOCK_REREAD_SECONDS = 60.0

# the times a new row is stamped with as it is written, where its code gave none (the models' defaults
# are this host's clock: what a row written outside a Database's sessions, by a migration say, gets)
STAMPED = ("created_at", "computed_at")


def is_sqlite(url: str) -> bool:
    return url.startswith("sqlite")


def make_engine(url: str, *, immediate: bool = False) -> Engine:
    if not is_sqlite(url):
        return create_engine(url, pool_pre_ping=True, pool_size=5, max_overflow=10, json_serializer=finite_dumps)
    # SQLite connections are cheap: enough for every threadpool worker to hold one
    engine = create_engine(url, connect_args={"timeout": 30, "check_same_thread": False}, pool_size=20,
                           max_overflow=40, pool_timeout=10, json_serializer=finite_dumps)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):
        dbapi_conn.isolation_level = None  # we issue BEGIN ourselves
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA busy_timeout=30000")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn):
        conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

    return engine


class Database:
    """The read and write session factories of one database."""

    def __init__(self, url: str, *, clock=utcnow):
        self.url = url
        self.clock = clock  # this host's clock, naive UTC (a test gives it a host's whose clock is off)
        self.sqlite = is_sqlite(url)
        self.read_engine = make_engine(url)
        self.write_engine = make_engine(url, immediate=True) if self.sqlite else self.read_engine
        self._read = sessionmaker(self.read_engine, expire_on_commit=False, info={"clock": self.now})
        self._write = sessionmaker(self.write_engine, expire_on_commit=False, info={"clock": self.now})
        for factory in (self._read, self._write):
            event.listen(factory, "before_flush", _stamp_new_rows)
        self._prepared: dict = {}
        self.loop_connections = LoopConnections(self.read_engine)
        self._clock_offset = timedelta(0)
        self._clock_read_at: float | None = None  # monotonic time of the last reading; None: never read

    def now(self) -> datetime:
        """The database's clock, as naive UTC: what leases and worker presence are written and judged by.

        Hosts sharing a PostgreSQL each judged them by their own clock: a worker host 40 s ahead saw
        every running job's lease as expired and took the jobs from their workers, and one 40 s behind
        had its own taken. The offset of the database's clock from this host's is read once a minute
        (a reading that fails keeps the last one). SQLite lives on one host: its clock is this one."""
        if self.sqlite:
            return self.clock()
        tick = time.monotonic()
        if self._clock_read_at is None or tick - self._clock_read_at > CLOCK_REREAD_SECONDS:
            try:
                self._clock_offset = self._read_clock_offset()
            except DBAPIError:
                if self._clock_read_at is None:
                    raise  # a database away: the caller's statement would have failed too
            self._clock_read_at = tick
        return self.clock() + self._clock_offset

    def _read_clock_offset(self) -> timedelta:
        with self.read_engine.connect() as conn:
            before = self.clock()
            theirs = conn.execute(text("SELECT clock_timestamp() AT TIME ZONE 'UTC'")).scalar_one()
            after = self.clock()
        return theirs - (before + (after - before) / 2)

    @contextmanager
    def read(self) -> Iterator[Session]:
        with self._read() as s:
            yield s

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A short write transaction, committed on success, rolled back on error."""
        with self._write() as s, s.begin():
            yield s

    def lock(self, session: Session, name: str) -> None:
        """Serialise the write transactions that take lock `name`, until `session` commits.

        Postgres takes a transaction advisory lock. On SQLite this only starts the
        transaction: its BEGIN IMMEDIATE already serialises every writer, but the
        session begins lazily, at its first statement."""
        if self.sqlite:
            session.connection()
        else:
            key = int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "big", signed=True)
            session.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": key})

    def prepared_read(self, statement) -> "PreparedRead":
        """`statement` compiled once for the read engine (see PreparedRead)."""
        if (prepared := self._prepared.get(statement)) is None:
            prepared = self._prepared[statement] = PreparedRead(self.read_engine, statement, self.loop_connections)
        return prepared

    def dispose(self) -> None:
        self.loop_connections.close_all()
        self.read_engine.dispose()
        if self.write_engine is not self.read_engine:
            self.write_engine.dispose()


def db_now(session: Session) -> datetime:
    """The clock of `session`'s database (Database.now), as naive UTC, once `session`'s transaction
    holds the database; this host's for a session of no Database.

    Every time the service writes is read from it: a job queued by an API host whose clock ran a
    minute ahead was created a minute after its worker had started it, and a dataset uploaded on one a
    minute behind, after a diagnosis had started, read as uploaded before it (app.boundaries). It is
    read after the transaction begins: SQLite's BEGIN IMMEDIATE waits there for the writer before it,
    and a time read before the wait was written as the moment after it (a job whose queuing held the
    lock 2 s was started 2 s before it was created)."""
    session.connection()  # begins it: on SQLite, BEGIN IMMEDIATE (PostgreSQL's claim skips locked rows)
    clock = session.info.get("clock")
    return clock() if clock is not None else utcnow()


def _stamp_new_rows(session: Session, _flush_context, _instances) -> None:
    """Before a flush: each new row's STAMPED times its code left unset, from `db_now`."""
    unset = [(row, column) for row in session.new for column in STAMPED
             if hasattr(type(row), column) and getattr(row, column) is None]
    if unset:
        now = db_now(session)
        for row, column in unset:
            setattr(row, column, now)


def _on_event_loop() -> bool:
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return False
    return True


class LoopConnections:
    """A DBAPI connection kept by each thread that runs an event loop, for its prepared reads.

    The job poll and the liveness probe read on the API's event loop, one statement at a time;
    taking a connection from SQLAlchemy's pool and giving it back (its queue's lock and condition,
    the checkin's reset) cost more than the SQLite read itself: 0.37 of a poll's 0.70 in `poll_job`
    under cProfile. The driver's connection is detached from the pool, so it holds none of the
    pool's places, and is closed by `close_all` (the app's shutdown) or when a read on it fails
    (by the driver: the pool's reset of a lost connection would log a traceback). Other threads
    (the threadpool's) read on pooled connections as before: only a loop's is kept, one a process
    for the server, however many threads the pool serves."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self._local = threading.local()
        self._kept: list = []  # every thread's, for close_all
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._kept)

    def get(self):
        conn = getattr(self._local, "conn", None)
        if conn is None:
            pooled = self.engine.raw_connection()  # through the pool: its connect events (SQLite's PRAGMAs) ran
            conn = pooled.dbapi_connection
            pooled.detach()  # the driver's connection is this thread's now, closed by its close, not reset
            with self._lock:
                self._kept.append(conn)
            self._local.conn = conn
        return conn

    def drop(self) -> bool:
        """Close this thread's connection, if it kept one (True)."""
        conn = getattr(self._local, "conn", None)
        if conn is None:
            return False
        self._local.conn = None
        with self._lock:
            self._kept.remove(conn)
        _close_quietly(conn)
        return True

    def close_all(self) -> None:
        with self._lock:
            kept, self._kept = self._kept, []
        for conn in kept:
            _close_quietly(conn)
        self._local = threading.local()


def _close_quietly(conn) -> None:
    try:
        conn.close()
    except Exception:  # a connection already broken (the reason it is dropped) may fail to close
        pass


class PreparedRead:
    """One SELECT, compiled once for its engine's dialect and run on a DBAPI connection.

    For the job poll, most of the service's requests: SQLAlchemy's execution of an already
    compiled statement (the connection's begin, the execution context, the result object) took
    126 µs of a poll's 187 µs of CPU, and the query itself 27 µs. The columns are converted by
    their own types' result processors (JSON text to dicts, SQLite's date strings to datetimes),
    so a row reads as the same dict a Core `.mappings()` row gives. On an event loop the read
    runs on the loop's kept connection (`LoopConnections`), elsewhere on a pooled one. A SQLite
    read is one autocommit statement; on PostgreSQL the driver's implicit transaction is rolled
    back after it, as the pool does when a connection comes back. A kept connection that fails
    is closed and the read is run once more on a new one, as the pool's pre-ping would have
    found a PostgreSQL restarted under it: a database that is away still fails the read.
    """

    def __init__(self, engine: Engine, statement, loop_connections: LoopConnections):
        dialect = engine.dialect
        compiled = statement.compile(dialect=dialect)
        self.engine, self.sql, self.loop_connections = engine, str(compiled), loop_connections
        self.rollback = dialect.name != "sqlite"  # SQLite reads autocommit (make_engine)
        self.driver_error = dialect.loaded_dbapi.Error
        self.order = list(compiled.positiontup) if compiled.positional else None
        # each parameter as its type binds it (a datetime as SQLite's stored text, say)
        self.bind = {name: b.type.dialect_impl(dialect).bind_processor(dialect) for name, b in compiled.binds.items()}
        self.columns = list(statement.selected_columns)
        self.keys = [c.key for c in self.columns]
        self.convert = None  # from the first cursor: a type's processor may depend on the driver's type code

    def first(self, **params) -> dict | None:
        """The first row as {column key: value}, or None; `params` by the statement's bind names."""
        params = {k: (f(v) if (f := self.bind.get(k)) is not None else v) for k, v in params.items()}
        args = tuple(params[name] for name in self.order) if self.order is not None else params
        kept = _on_event_loop()
        tries = 2 if kept else 1  # a kept connection may have failed alone: once more, on a new one
        for attempt in range(tries):
            try:
                row = self._fetch(args, kept)
                break
            except self.driver_error as e:
                if kept:
                    self.loop_connections.drop()  # a connection that failed is not used again
                if attempt == tries - 1:  # as SQLAlchemy raises it (a database away: OperationalError, a 503)
                    raise DBAPIError.instance(self.sql, args, e, self.driver_error) from e
        if row is None:
            return None
        return {k: (f(v) if f is not None else v) for k, f, v in zip(self.keys, self.convert, row)}

    def _fetch(self, args, kept: bool):
        conn = None
        try:
            # a connection that cannot be made raises the driver's error
            conn = self.loop_connections.get() if kept else self.engine.raw_connection()
            cursor = conn.cursor()
            cursor.execute(self.sql, args)
            row = cursor.fetchone()
            if self.convert is None:
                dialect = self.engine.dialect
                self.convert = [c.type.dialect_impl(dialect).result_processor(dialect, d[1])
                                for c, d in zip(self.columns, cursor.description)]
            cursor.close()
            if kept and self.rollback:
                conn.rollback()
            return row
        finally:
            if conn is not None and not kept:
                conn.close()  # back to the pool, which rolls it back


@lru_cache
def get_database(url: str | None = None) -> Database:
    return Database(url or get_settings().db_url)


def quiet_alembic() -> None:
    """Call before alembic is first imported: it logs each of its plugins at INFO then ("setup
    plugin alembic.autogenerate.schemas", seven lines at every start); its "Running upgrade" lines stay."""
    import logging

    logging.getLogger("alembic.runtime.plugins").setLevel(logging.WARNING)


def upgrade(settings: Settings | None = None, revision: str = "head") -> None:
    """Upgrade the database to the Alembic head, or to `revision` (SQLite and Postgres share the migrations)."""
    from pathlib import Path

    quiet_alembic()
    from alembic import command
    from alembic.config import Config

    settings = settings or get_settings()
    settings.ensure_dirs()
    here = Path(__file__).resolve().parent.parent / "migrations"
    cfg = Config()
    cfg.set_main_option("script_location", str(here))
    cfg.set_main_option("sqlalchemy.url", settings.db_url.replace("%", "%%"))
    command.upgrade(cfg, revision)
