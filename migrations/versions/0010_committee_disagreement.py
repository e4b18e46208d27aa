"""Query by committee: each suggestion's committee disagreement (and its index, for the disagreement queue order)
and the committee size of a project's retrain.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-22 09:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0010'
down_revision = '0009'
branch_labels = None
depends_on = None


def upgrade() -> None:
    # plain ADD COLUMNs (no table copy on SQLite); existing projects retrain one CNN, as before
    with op.batch_alter_table('suggestion', schema=None) as batch_op:
        batch_op.add_column(sa.Column('disagreement', sa.Float(), nullable=True))
        batch_op.create_index('ix_suggestion_disagreement', ['project_id', 'source', 'disagreement'], unique=False)
    with op.batch_alter_table('suggester', schema=None) as batch_op:
        batch_op.add_column(sa.Column('committee', sa.Integer(), nullable=False, server_default='1'))


def downgrade() -> None:
    # a project on the disagreement order goes back to breadth-first: the order is gone with its column
    op.execute("UPDATE suggester SET queue_order = 'breadth-first' WHERE queue_order = 'disagreement'")
    with op.batch_alter_table('suggestion', schema=None) as batch_op:
        batch_op.drop_index('ix_suggestion_disagreement')
    conn = op.get_bind()
    if conn.dialect.name == "sqlite":
        op.execute("ALTER TABLE suggestion DROP COLUMN disagreement")  # in place, no table copy
        op.execute("ALTER TABLE suggester DROP COLUMN committee")
    else:
        op.drop_column('suggestion', 'disagreement')
        op.drop_column('suggester', 'committee')
