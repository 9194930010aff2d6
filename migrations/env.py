"""Alembic environment: the URL comes from the caller (app.db.upgrade) or E4P settings."""

from alembic import context
from sqlalchemy import create_engine

from app.models import Base

config = context.config
url = config.get_main_option("sqlalchemy.url")
if not url:
    from app.settings import get_settings

    url = get_settings().db_url


def run() -> None:
    engine = create_engine(url)
    with engine.connect() as conn:
        context.configure(connection=conn, target_metadata=Base.metadata, render_as_batch=url.startswith("sqlite"))
        with context.begin_transaction():
            context.run_migrations()
    engine.dispose()


run()
