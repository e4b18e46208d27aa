"""The migrations produce exactly the models' schema, on SQLite and PostgreSQL."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, text

import app.models as models
from app.core.db import get_database, migrate


def test_migrations_match_models(settings) -> None:
    migrate(settings)  # idempotent: the copy is migrated already
    db = get_database(settings)
    with db.engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True, "compare_server_default": False})
        assert compare_metadata(ctx, models.metadata) == []
        tables = set(inspect(conn).get_table_names())
    assert {t.name for t in models.metadata.sorted_tables} <= tables
    assert "alembic_version" in tables


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_sqlite_connection_settings(settings) -> None:
    db = get_database(settings)
    with db.engine.connect() as conn:
        assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
        assert conn.execute(text("PRAGMA busy_timeout")).scalar() >= 5000
