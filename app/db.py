"""Engines and sessions for SQLite (embedded default) and PostgreSQL.

SQLite runs in WAL mode so readers never wait for the writer, with a busy
timeout, and every *write* transaction starts with BEGIN IMMEDIATE: a deferred
transaction that reads and then tries to write can fail with "database is
locked" without waiting, which is exactly the race between workers claiming
jobs. Reads use a second engine with ordinary deferred transactions.
"""

from __future__ import annotations

import hashlib
from contextlib import contextmanager
from functools import lru_cache
from typing import Iterator

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from .finite import dumps as finite_dumps
from .settings import Settings, get_settings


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

    def __init__(self, url: str):
        self.url = url
        self.sqlite = is_sqlite(url)
        self.read_engine = make_engine(url)
        self.write_engine = make_engine(url, immediate=True) if self.sqlite else self.read_engine
        self._read = sessionmaker(self.read_engine, expire_on_commit=False)
        self._write = sessionmaker(self.write_engine, expire_on_commit=False)
        self._prepared: dict = {}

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
            prepared = self._prepared[statement] = PreparedRead(self.read_engine, statement)
        return prepared

    def dispose(self) -> None:
        self.read_engine.dispose()
        if self.write_engine is not self.read_engine:
            self.write_engine.dispose()


class PreparedRead:
    """One SELECT, compiled once for its engine's dialect and run on a pooled DBAPI connection.

    For the job poll, most of the service's requests: SQLAlchemy's execution of an already
    compiled statement (the connection's begin, the execution context, the result object) took
    126 µs of a poll's 187 µs of CPU, and the query itself 27 µs. The columns are converted by
    their own types' result processors (JSON text to dicts, SQLite's date strings to datetimes),
    so a row reads as the same dict a Core `.mappings()` row gives. A SQLite read here is one
    autocommit statement; on PostgreSQL the driver's implicit transaction is rolled back as the
    connection goes back to the pool.
    """

    def __init__(self, engine: Engine, statement):
        dialect = engine.dialect
        compiled = statement.compile(dialect=dialect)
        self.engine, self.sql = engine, str(compiled)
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
        conn = None
        try:
            conn = self.engine.raw_connection()  # a connection the pool cannot make raises the driver's error
            cursor = conn.cursor()
            cursor.execute(self.sql, args)
            row = cursor.fetchone()
            if self.convert is None:
                dialect = self.engine.dialect
                self.convert = [c.type.dialect_impl(dialect).result_processor(dialect, d[1])
                                for c, d in zip(self.columns, cursor.description)]
            cursor.close()
        except self.driver_error as e:  # as SQLAlchemy raises it (a database away: OperationalError, a 503)
            raise DBAPIError.instance(self.sql, args, e, self.driver_error) from e
        finally:
            if conn is not None:
                conn.close()  # back to the pool
        if row is None:
            return None
        return {k: (f(v) if f is not None else v) for k, f, v in zip(self.keys, self.convert, row)}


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
