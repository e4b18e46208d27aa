"""The policy's difficulty labels as a suggester: what the imported labels file was, on the suggester row.

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-22 11:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0009'
down_revision = '0008'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('suggester', schema=None) as batch_op:
        batch_op.add_column(sa.Column('difficulty', sa.JSON(), nullable=True))


def downgrade() -> None:
    # a difficulty suggester cannot be told apart from an artifact one without the column: its rows go with it
    op.execute("DELETE FROM suggestion WHERE source = 'difficulty'")
    op.execute("UPDATE suggester SET source = 'artifact' WHERE source = 'difficulty'")
    conn = op.get_bind()
    if conn.dialect.name == "sqlite":
        op.execute("ALTER TABLE suggester DROP COLUMN difficulty")  # in place, no table copy
    else:
        op.drop_column('suggester', 'difficulty')
