"""Alembic environment: the URL comes from the caller (app.db.upgrade) or E4P settings."""

import fcntl
from contextlib import contextmanager

from alembic import context
from sqlalchemy import create_engine, text

from app.models import Base

config = context.config
url = config.get_main_option("sqlalchemy.url")
if not url:
    from app.settings import get_settings

    url = get_settings().db_url

# any constant: the advisory lock PostgreSQL holds while one process upgrades
UPGRADE_LOCK = 0x6534_7075_7067


@contextmanager
def one_upgrade_at_a_time(engine):
    """Processes started together each upgrade the database (`e4p serve` and `e4p worker`, compose's
    api and worker, a worker per host): one at a time, and the next finds it at head. Two at once
    both ran a migration: one failed, and on SQLite a table rebuild (0005) left its copy behind."""
    if engine.dialect.name == "sqlite":
        database = engine.url.database
        if not database or database == ":memory:":
            yield
            return
        with open(f"{database}.upgrade-lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            yield
        return
    with engine.connect() as conn:  # held on a connection of its own
        conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": UPGRADE_LOCK})
        conn.commit()
        try:
            yield
        finally:  # a session lock outlives the `with`: the pool keeps its connection open
            conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": UPGRADE_LOCK})
            conn.commit()


def run() -> None:
    engine = create_engine(url)
    try:
        with one_upgrade_at_a_time(engine), engine.connect() as conn:
            context.configure(connection=conn, target_metadata=Base.metadata,
                              render_as_batch=url.startswith("sqlite"))
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


run()
