"""Shared pieces of the DB models: the metadata naming convention and UTC time."""

from __future__ import annotations

import datetime as dt

from sqlmodel import SQLModel

# Named constraints let alembic's SQLite batch mode drop and recreate them by name (FACTS.md).
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_N_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}
SQLModel.metadata.naming_convention = NAMING_CONVENTION


def utcnow() -> dt.datetime:
    """Timezone-aware now: sqlmodel 0.0.50 rejects naive datetimes."""
    return dt.datetime.now(dt.UTC)
