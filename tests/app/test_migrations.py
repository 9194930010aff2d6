"""The migrations build exactly the schema the models declare, on SQLite and PostgreSQL."""

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import create_engine

from app.db import upgrade
from app.models import Base
from app.settings import Settings

from ..helpers import pg_database_or_skip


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
