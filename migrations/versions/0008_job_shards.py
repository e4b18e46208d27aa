"""Sharded runs: a job's parent (the rollout or calibrate job whose shard it is) and its shard key.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-22 08:10:00
"""

from __future__ import annotations

import sqlalchemy as sa
import sqlmodel  # noqa: F401  (autogenerate writes sqlmodel.sql.sqltypes.* names)
from alembic import op

revision = '0008'
down_revision = '0007'
branch_labels = None
depends_on = None


def upgrade() -> None:
    # plain ADD COLUMNs (no table copy on SQLite); the parent is informative, like snapshot_id: no foreign key
    with op.batch_alter_table('job', schema=None) as batch_op:
        batch_op.add_column(sa.Column('parent_id', sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column('shard_key', sqlmodel.sql.sqltypes.AutoString(length=64), nullable=True))
        batch_op.create_index(batch_op.f('ix_job_parent_id'), ['parent_id'], unique=False)


def downgrade() -> None:
    with op.batch_alter_table('job', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_job_parent_id'))
    conn = op.get_bind()
    if conn.dialect.name == "sqlite":
        op.execute("ALTER TABLE job DROP COLUMN shard_key")  # in place, no table copy
        op.execute("ALTER TABLE job DROP COLUMN parent_id")
    else:
        op.drop_column('job', 'shard_key')
        op.drop_column('job', 'parent_id')
