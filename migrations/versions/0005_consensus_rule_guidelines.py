"""Project settings: the consensus rule named as what it is, guidelines, who may label; method "plurality".

Existing projects keep the rule they had (the most votes wins: "plurality", minimum share 0); new ones get
the strict majority. A resolved frame whose winning label had no more than half of the votes is renamed
from "majority" to "plurality", which is what it was.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-22 08:10:00
"""

from __future__ import annotations

import json
from collections import Counter

import sqlalchemy as sa
import sqlmodel  # noqa: F401  (autogenerate writes sqlmodel.sql.sqltypes.* names)
from alembic import op

revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None

COLUMNS = ('labellers', 'guidelines', 'min_share', 'consensus_rule')


def _counts(value: object) -> Counter:
    return Counter(json.loads(value) if isinstance(value, str) else (value or {}))


def upgrade() -> None:
    # plain ADD COLUMNs with constant defaults: no copy of the project table on SQLite
    with op.batch_alter_table('project', schema=None) as batch_op:
        batch_op.add_column(sa.Column('consensus_rule', sqlmodel.sql.sqltypes.AutoString(length=16), nullable=False,
                                      server_default='plurality'))
        batch_op.add_column(sa.Column('min_share', sa.Float(), nullable=False, server_default='0'))
        batch_op.add_column(sa.Column('guidelines', sa.Text(), nullable=False, server_default=''))
        batch_op.add_column(sa.Column('labellers', sa.JSON(), nullable=True))
    conn = op.get_bind()
    rows = conn.execute(sa.text(
        "SELECT frame_id, counts, n_votes FROM consensus WHERE method = 'majority' AND status = 'resolved'")).all()
    for frame_id, counts, n_votes in rows:
        top = max(_counts(counts).values(), default=0)
        if 2 * top <= n_votes:
            conn.execute(sa.text("UPDATE consensus SET method = 'plurality' WHERE frame_id = :f"), {"f": frame_id})


def downgrade() -> None:
    conn = op.get_bind()
    # Back to the one rule 0004 knew (the most votes wins unless tied or out-voted by "unsure"): frames the
    # strict majority or a minimum share sent to review resolve again, and "plurality" is called "majority".
    rows = conn.execute(sa.text(
        "SELECT frame_id, counts, n_votes, n_unsure FROM consensus "
        "WHERE adjudicated_label IS NULL AND (status = 'review' OR method = 'plurality')")).all()
    for frame_id, counts, n_votes, n_unsure in rows:
        ranked = _counts(counts).most_common()
        if not ranked or (len(ranked) > 1 and ranked[1][1] == ranked[0][1]) or n_unsure >= ranked[0][1]:
            continue
        label, top = ranked[0]
        conn.execute(
            sa.text("UPDATE consensus SET status = 'resolved', label = :l, method = :m WHERE frame_id = :f"),
            {"l": label, "m": "unanimous" if top == n_votes else "majority", "f": frame_id})
    if conn.dialect.name == "sqlite":
        # batch mode would copy the project table, and dropping the old one cascades to everything in it
        # (foreign keys are on); SQLite >= 3.35 drops plain columns in place
        for name in COLUMNS:
            op.execute(f"ALTER TABLE project DROP COLUMN {name}")
    else:
        for name in COLUMNS:
            op.drop_column('project', name)
