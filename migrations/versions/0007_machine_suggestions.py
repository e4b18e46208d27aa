"""Machine suggestions (a suggester's label and confidence per frame, apart from the votes) and each project's
suggester / active-learning settings.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-22 07:40:21
"""

from __future__ import annotations

import sqlalchemy as sa
import sqlmodel  # noqa: F401  (autogenerate writes sqlmodel.sql.sqltypes.* names)
from alembic import op

revision = '0007'
down_revision = '0006'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('suggester',
    sa.Column('project_id', sa.Integer(), nullable=False),
    sa.Column('source', sqlmodel.sql.sqltypes.AutoString(length=16), nullable=False),
    sa.Column('artifact_id', sqlmodel.sql.sqltypes.AutoString(length=32), nullable=True),
    sa.Column('display', sqlmodel.sql.sqltypes.AutoString(length=16), nullable=False),
    sa.Column('queue_order', sqlmodel.sql.sqltypes.AutoString(length=16), nullable=False),
    sa.Column('retrain_every', sa.Integer(), nullable=True),
    sa.Column('retrain_epochs', sa.Integer(), nullable=False),
    sa.Column('retrain_base', sa.Integer(), nullable=False),
    sa.Column('retrain_job_id', sa.Integer(), nullable=True),
    sa.Column('suggest_job_id', sa.Integer(), nullable=True),
    sa.Column('message', sqlmodel.sql.sqltypes.AutoString(length=500), nullable=False),
    sa.Column('computed_at', sqlmodel.sql.sqltypes.UTCDateTime(), nullable=True),
    sa.Column('updated_by', sa.Integer(), nullable=True),
    sa.Column('updated_at', sqlmodel.sql.sqltypes.UTCDateTime(), nullable=False),
    sa.ForeignKeyConstraint(['artifact_id'], ['artifact.id'], name=op.f('fk_suggester_artifact_id_artifact'), ondelete='SET NULL'),
    sa.ForeignKeyConstraint(['project_id'], ['project.id'], name=op.f('fk_suggester_project_id_project'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['retrain_job_id'], ['job.id'], name=op.f('fk_suggester_retrain_job_id_job'), ondelete='SET NULL'),
    sa.ForeignKeyConstraint(['suggest_job_id'], ['job.id'], name=op.f('fk_suggester_suggest_job_id_job'), ondelete='SET NULL'),
    sa.ForeignKeyConstraint(['updated_by'], ['user.id'], name=op.f('fk_suggester_updated_by_user'), ondelete='SET NULL'),
    sa.PrimaryKeyConstraint('project_id', name=op.f('pk_suggester'))
    )
    op.create_table('suggestion',
    sa.Column('frame_id', sa.Integer(), nullable=False),
    sa.Column('source', sqlmodel.sql.sqltypes.AutoString(length=16), nullable=False),
    sa.Column('project_id', sa.Integer(), nullable=False),
    sa.Column('label', sqlmodel.sql.sqltypes.AutoString(length=16), nullable=False),
    sa.Column('confidence', sa.Float(), nullable=False),
    sa.Column('margin', sa.Float(), nullable=False),
    sa.Column('uncertainty', sa.Float(), nullable=False),
    sa.Column('probs', sa.JSON(), nullable=False),
    sa.Column('artifact_id', sqlmodel.sql.sqltypes.AutoString(length=32), nullable=True),
    sa.Column('created_at', sqlmodel.sql.sqltypes.UTCDateTime(), nullable=False),
    sa.ForeignKeyConstraint(['frame_id'], ['frame.id'], name=op.f('fk_suggestion_frame_id_frame'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['project_id'], ['project.id'], name=op.f('fk_suggestion_project_id_project'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('frame_id', 'source', name=op.f('pk_suggestion'))
    )
    with op.batch_alter_table('suggestion', schema=None) as batch_op:
        batch_op.create_index('ix_suggestion_order', ['project_id', 'source', 'uncertainty'], unique=False)



def downgrade() -> None:
    with op.batch_alter_table('suggestion', schema=None) as batch_op:
        batch_op.drop_index('ix_suggestion_order')

    op.drop_table('suggestion')
    op.drop_table('suggester')
