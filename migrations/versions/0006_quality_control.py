"""Quality control: gold frames (a researcher's answer), reviewers' accept / reject of a frame's votes.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-22 10:30:00
"""

from __future__ import annotations

import json
from collections import Counter

import sqlalchemy as sa
import sqlmodel  # noqa: F401  (autogenerate writes sqlmodel.sql.sqltypes.* names)
from alembic import op

revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('frame_review',
    sa.Column('frame_id', sa.Integer(), nullable=False),
    sa.Column('project_id', sa.Integer(), nullable=False),
    sa.Column('decision', sqlmodel.sql.sqltypes.AutoString(length=16), nullable=False),
    sa.Column('comment', sqlmodel.sql.sqltypes.AutoString(length=1000), nullable=False),
    sa.Column('reviewer_id', sa.Integer(), nullable=True),
    sa.Column('label', sqlmodel.sql.sqltypes.AutoString(length=16), nullable=True),
    sa.Column('at', sqlmodel.sql.sqltypes.UTCDateTime(), nullable=False),
    sa.ForeignKeyConstraint(['frame_id'], ['frame.id'], name=op.f('fk_frame_review_frame_id_frame'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['project_id'], ['project.id'], name=op.f('fk_frame_review_project_id_project'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['reviewer_id'], ['user.id'], name=op.f('fk_frame_review_reviewer_id_user'), ondelete='SET NULL'),
    sa.PrimaryKeyConstraint('frame_id', name=op.f('pk_frame_review'))
    )
    with op.batch_alter_table('frame_review', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_frame_review_project_id'), ['project_id'], unique=False)

    op.create_table('gold_label',
    sa.Column('frame_id', sa.Integer(), nullable=False),
    sa.Column('project_id', sa.Integer(), nullable=False),
    sa.Column('label', sqlmodel.sql.sqltypes.AutoString(length=16), nullable=False),
    sa.Column('created_by', sa.Integer(), nullable=True),
    sa.Column('created_at', sqlmodel.sql.sqltypes.UTCDateTime(), nullable=False),
    sa.ForeignKeyConstraint(['created_by'], ['user.id'], name=op.f('fk_gold_label_created_by_user'), ondelete='SET NULL'),
    sa.ForeignKeyConstraint(['frame_id'], ['frame.id'], name=op.f('fk_gold_label_frame_id_frame'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['project_id'], ['project.id'], name=op.f('fk_gold_label_project_id_project'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('frame_id', name=op.f('pk_gold_label'))
    )
    with op.batch_alter_table('gold_label', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_gold_label_project_id'), ['project_id'], unique=False)

    # a plain ADD COLUMN (no table copy on SQLite)
    with op.batch_alter_table('consensus', schema=None) as batch_op:
        batch_op.add_column(sa.Column('review_decision', sqlmodel.sql.sqltypes.AutoString(length=16), nullable=True))




def _resolve(counts: Counter, n_votes: int, n_unsure: int, rule: str, min_share: float) -> tuple[str, str | None, str | None]:
    """0005's rules for a frame with all its votes: (status, label, method)."""
    ranked = counts.most_common()
    if not ranked or (len(ranked) > 1 and ranked[1][1] == ranked[0][1]) or n_unsure >= ranked[0][1]:
        return "review", None, None
    label, top = ranked[0]
    if (rule == "majority" and 2 * top <= n_votes) or (rule == "plurality" and top < min_share * n_votes - 1e-9):
        return "review", None, None
    method = "unanimous" if top == n_votes else "majority" if 2 * top > n_votes else "plurality"
    return "resolved", label, method


def downgrade() -> None:
    conn = op.get_bind()
    # without rejections, a frame rejected by a reviewer resolves from its votes again
    rows = conn.execute(sa.text(
        "SELECT c.frame_id, c.counts, c.n_votes, c.n_unsure, p.consensus_rule, p.min_share FROM consensus c "
        "JOIN project p ON p.id = c.project_id "
        "WHERE c.review_decision = 'rejected' AND c.status = 'review' AND c.adjudicated_label IS NULL")).all()
    for frame_id, counts, n_votes, n_unsure, rule, min_share in rows:
        status, label, method = _resolve(Counter(json.loads(counts) if isinstance(counts, str) else counts or {}),
                                         n_votes, n_unsure, rule, min_share)
        conn.execute(sa.text("UPDATE consensus SET status = :s, label = :l, method = :m WHERE frame_id = :f"),
                     {"s": status, "l": label, "m": method, "f": frame_id})
    if conn.dialect.name == "sqlite":
        op.execute("ALTER TABLE consensus DROP COLUMN review_decision")  # in place, no table copy
    else:
        op.drop_column('consensus', 'review_decision')
    with op.batch_alter_table('gold_label', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_gold_label_project_id'))
    op.drop_table('gold_label')
    with op.batch_alter_table('frame_review', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_frame_review_project_id'))
    op.drop_table('frame_review')
