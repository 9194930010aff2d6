"""Ids never given again on SQLite: AUTOINCREMENT on the tables whose ids the API shows.

Without it SQLite gives a new row the largest id in use plus one, so deleting the newest dataset,
run or project (and its jobs) gave its id to the next one. PostgreSQL's sequences never reuse an
id, so this is a no-op there. SQLite cannot add AUTOINCREMENT to a table: each is rebuilt (batch
mode copies the rows, their ids included, and the indexes and constraints). The migration's
connection has foreign keys off, so dropping the old tables cascades nothing.

Revision ID: 0005
Revises: 0004
"""
from alembic import op


revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None

TABLES = ("api_keys", "projects", "datasets", "jobs", "curves", "boundaries", "runs")


def _rebuild(autoincrement: bool) -> None:
    if op.get_bind().dialect.name != "sqlite":
        return
    for table in TABLES:
        with op.batch_alter_table(table, recreate="always", table_kwargs={"sqlite_autoincrement": autoincrement}):
            pass


def upgrade() -> None:
    _rebuild(True)


def downgrade() -> None:
    _rebuild(False)
