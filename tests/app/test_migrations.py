"""The migrations build exactly the schema the models declare, on SQLite and PostgreSQL."""

import json
import os
import subprocess
import sys

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import create_engine, inspect, text

from app.db import upgrade
from app.models import Base
from app.settings import Settings

from ..helpers import ROOT, pg_database_or_skip

HEAD = max(p.name.split("_")[0] for p in (ROOT / "migrations" / "versions").glob("0*.py"))


@pytest.mark.parametrize("database", ["sqlite", "postgres"])
def test_the_migrated_schema_is_the_models_schema(tmp_path, database):
    url = None
    if database == "postgres":
        url, drop = pg_database_or_skip()
    try:
        settings = Settings(data_dir=tmp_path / "var", **({"database_url": url} if url else {}))
        upgrade(settings)
        engine = create_engine(settings.db_url)
        with engine.connect() as conn:
            diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata)
        engine.dispose()
        # a model change without its migration shows here as what `alembic revision --autogenerate` would write
        assert diff == []
    finally:
        if url:
            drop()


@pytest.mark.parametrize("database", ["sqlite", "postgres"])
def test_an_id_once_deleted_is_never_given_again_and_upgrading_keeps_every_row(tmp_path, database):
    """A database made before 0005 keeps its rows, ids and links; after it, the newest dataset
    deleted, the next one gets a new id (SQLite gave the deleted one's again)."""
    url = None
    if database == "postgres":
        url, drop = pg_database_or_skip()
    dataset = text("INSERT INTO datasets (project_id, source, name, sha256, size_bytes, format, n_episodes, n_frames, "
                   "features, stats, created_at) VALUES (:p, 'pt', :n, :n, 1, 'parquet', 1, 2, '{}', '{}', "
                   "'2026-12-01 00:00:00') RETURNING id")
    try:
        settings = Settings(data_dir=tmp_path / "var", **({"database_url": url} if url else {}))
        upgrade(settings, "0004")
        engine = create_engine(settings.db_url)
        with engine.begin() as conn:
            p = conn.execute(text(
                "INSERT INTO projects (name, action_key, context_keys, action_horizon, sigma, n_flow_times, "
                "auto_diagnose, created_at) VALUES ('p', 'action', '[]', 2, 0.05, 24, true, '2026-12-01 00:00:00') "
                "RETURNING id")).scalar_one()
            made = [conn.execute(dataset, {"p": p, "n": n}).scalar_one() for n in ("d1", "d2")]
        engine.dispose()
        upgrade(settings)
        engine = create_engine(settings.db_url)
        with engine.begin() as conn:
            assert conn.execute(text("SELECT id, project_id, name FROM datasets ORDER BY id")).all() == [
                (made[0], p, "d1"), (made[1], p, "d2")]
            # 0006 queued a describe of each, below anyone's jobs, to give it its episode prints
            queued = conn.execute(text("SELECT project_id, kind, status, priority, params, message FROM jobs "
                                       "ORDER BY id")).all()
            assert [(j[0], j[1], j[2], j[3], json.loads(j[4]) if isinstance(j[4], str) else j[4]) for j in queued] == [
                (p, "describe", "queued", -1, {"dataset_id": made[0]}), (p, "describe", "queued", -1,
                                                                          {"dataset_id": made[1]})]
            assert queued[0][5].startswith("queued (its episode prints: it was stored before uploads were checked")
            conn.execute(text("DELETE FROM datasets WHERE id = :i"), {"i": made[1]})
            again = conn.execute(dataset, {"p": p, "n": "d3"}).scalar_one()
        engine.dispose()
        assert again > made[1]
    finally:
        if url:
            drop()


@pytest.mark.parametrize("database", ["sqlite", "postgres"])
def test_processes_started_together_upgrade_one_at_a_time(tmp_path, database):
    """`e4p serve` and `e4p worker` started together (compose's api and worker) each upgrade the
    database: every one succeeds and the schema is built once (two at once failed, and SQLite's
    table rebuild of 0005 left its copy behind)."""
    url = None
    if database == "postgres":
        url, drop = pg_database_or_skip()
    try:
        settings = Settings(data_dir=tmp_path / "var", **({"database_url": url} if url else {}))
        if url is None:
            upgrade(settings, "0004")  # SQLite from before its rebuild; PostgreSQL from nothing
        env = {**os.environ, "E4P_DATA_DIR": str(settings.data_dir), "PYTHONPATH": str(ROOT),
               **({"E4P_DATABASE_URL": url} if url else {})}
        procs = [subprocess.Popen([sys.executable, "-m", "app.cli", "upgrade"], env=env, cwd=ROOT, text=True,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in range(4)]
        outs = [p.communicate(timeout=120) for p in procs]
        assert [p.returncode for p in procs] == [0] * 4, [err[-500:] for _, err in outs]
        engine = create_engine(settings.db_url)
        with engine.connect() as conn:
            assert conn.execute(text("SELECT version_num FROM alembic_version")).all() == [(HEAD,)]
            assert not [t for t in inspect(conn).get_table_names() if t.startswith("_alembic_tmp")]
        engine.dispose()
    finally:
        if url:
            drop()
