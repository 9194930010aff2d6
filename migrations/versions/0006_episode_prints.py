"""Episode prints: an upload holding episodes a dataset of its project already holds, in other bytes, is refused.

Datasets uploaded before this revision have no prints until a `describe` job reads them again.

Revision ID: 0006
Revises: 0005
"""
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


def downgrade() -> None:
    op.drop_index('ix_episode_prints_project_digest', table_name='episode_prints')
    op.drop_index('ix_episode_prints_dataset_id', table_name='episode_prints')
    op.drop_table('episode_prints')
