"""Episode prints: an upload holding episodes a dataset of its project already holds, in other bytes, is refused.

Datasets uploaded before this revision have no prints until a `describe` job reads them again: one is
queued for each, below the jobs anyone queues (priority -1), and says which other datasets hold the
same recordings where any do.

Revision ID: 0006
Revises: 0005
"""
from datetime import datetime, timezone

from alembic import op
import sqlalchemy as sa


revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        'episode_prints',
        sa.Column('id', sa.Integer(), nullable=False),
        sa.Column('dataset_id', sa.Integer(), nullable=False),
        sa.Column('project_id', sa.Integer(), nullable=False),
        sa.Column('episode', sa.BigInteger(), nullable=False),
        sa.Column('digest', sa.String(length=32), nullable=False),
        sa.ForeignKeyConstraint(['dataset_id'], ['datasets.id'], ondelete='CASCADE'),
        sa.ForeignKeyConstraint(['project_id'], ['projects.id'], ondelete='CASCADE'),
        sa.PrimaryKeyConstraint('id'),
    )
    op.create_index('ix_episode_prints_dataset_id', 'episode_prints', ['dataset_id'], unique=False)
    op.create_index('ix_episode_prints_project_digest', 'episode_prints', ['project_id', 'digest'], unique=False)
    # the jobs table as this revision knows it (not app.models, which later revisions change)
    jobs = sa.table('jobs', *(sa.column(name, kind) for name, kind in (
        ('project_id', sa.Integer), ('kind', sa.String), ('status', sa.String), ('params', sa.JSON),
        ('priority', sa.Integer), ('attempts', sa.Integer), ('max_attempts', sa.Integer), ('progress', sa.Float),
        ('message', sa.Text), ('cancel_requested', sa.Boolean), ('created_at', sa.DateTime))))
    now = datetime.now(timezone.utc).replace(tzinfo=None)  # naive UTC, as the models write
    stored = op.get_bind().execute(sa.text("SELECT id, project_id FROM datasets ORDER BY id")).all()
    if stored:
        op.bulk_insert(jobs, [{'project_id': project_id, 'kind': 'describe', 'status': 'queued',
                               'params': {'dataset_id': dataset_id}, 'priority': -1, 'attempts': 0,
                               'max_attempts': 3, 'progress': 0.0, 'cancel_requested': False, 'created_at': now,
                               'message': 'queued (its episode prints: it was stored before uploads were checked '
                                          'for recordings already held)'}
                              for dataset_id, project_id in stored])


def downgrade() -> None:
    op.drop_index('ix_episode_prints_project_digest', table_name='episode_prints')
    op.drop_index('ix_episode_prints_dataset_id', table_name='episode_prints')
    op.drop_table('episode_prints')
