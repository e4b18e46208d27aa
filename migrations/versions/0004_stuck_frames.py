"""Stuck frames: a frame's own (lowered) k, and the log of what researchers did to frames.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-22 05:40:00
"""

from __future__ import annotations

import sqlalchemy as sa
import sqlmodel  # noqa: F401  (autogenerate writes sqlmodel.sql.sqltypes.* names)
from alembic import op

revision = '0004'
down_revision = '0003'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('frame_action',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('project_id', sa.Integer(), nullable=False),
    sa.Column('frame_id', sa.Integer(), nullable=False),
    sa.Column('user_id', sa.Integer(), nullable=True),
    sa.Column('action', sqlmodel.sql.sqltypes.AutoString(length=32), nullable=False),
    sa.Column('detail', sa.JSON(), nullable=False),
    sa.Column('at', sqlmodel.sql.sqltypes.UTCDateTime(), nullable=False),
    sa.ForeignKeyConstraint(['frame_id'], ['frame.id'], name=op.f('fk_frame_action_frame_id_frame'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['project_id'], ['project.id'], name=op.f('fk_frame_action_project_id_project'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['user_id'], ['user.id'], name=op.f('fk_frame_action_user_id_user'), ondelete='SET NULL'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_frame_action'))
    )
    with op.batch_alter_table('frame_action', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_frame_action_frame_id'), ['frame_id'], unique=False)
        batch_op.create_index('ix_frame_action_project_at', ['project_id', 'at'], unique=False)
    # a plain ADD COLUMN (no table copy on SQLite)
    with op.batch_alter_table('frame', schema=None) as batch_op:
        batch_op.add_column(sa.Column('k_override', sa.Integer(), nullable=True))
        batch_op.create_index('ix_frame_lowered', ['project_id', 'n_votes', 'k_override'], unique=False,
                              sqlite_where=sa.text('k_override IS NOT NULL'),
                              postgresql_where=sa.text('k_override IS NOT NULL'))


def downgrade() -> None:
    conn = op.get_bind()
    # Frames with a lowered k lost their upper slot rows: give them back, or the project's k would name slots
    # that do not exist.
    rows = conn.execute(sa.text(
        "SELECT f.id, f.k_override, p.k FROM frame f JOIN project p ON p.id = f.project_id "
        "WHERE f.k_override IS NOT NULL")).all()
    for frame_id, own_k, project_k in rows:
        for slot in range(own_k, project_k):
            conn.execute(sa.text("INSERT INTO frame_slot (frame_id, slot) VALUES (:f, :s)"), {"f": frame_id, "s": slot})
        # with the project's k again, fewer votes than k are open (unless a researcher decided the label)
        conn.execute(sa.text(
            "UPDATE consensus SET status = 'open', label = NULL, method = NULL "
            "WHERE frame_id = :f AND adjudicated_label IS NULL AND n_votes < :k"), {"f": frame_id, "k": project_k})
    with op.batch_alter_table('frame', schema=None) as batch_op:
        batch_op.drop_index('ix_frame_lowered')
    if conn.dialect.name == "sqlite":
        # batch mode would copy the frame table, and dropping the old one cascades to every vote (foreign keys
        # are on); SQLite >= 3.35 drops a plain column in place
        op.execute("ALTER TABLE frame DROP COLUMN k_override")
    else:
        op.drop_column('frame', 'k_override')
    with op.batch_alter_table('frame_action', schema=None) as batch_op:
        batch_op.drop_index('ix_frame_action_project_at')
        batch_op.drop_index(batch_op.f('ix_frame_action_frame_id'))
    op.drop_table('frame_action')
