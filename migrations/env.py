"""Alembic environment: the app's models are the target; `app.core.db.migrate` passes the connection."""

from __future__ import annotations

import sqlalchemy as sa
from alembic import context

import app.models  # noqa: F401  (registers every table)
from app.models import metadata

config = context.config


def _configure(connection: sa.Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=metadata,
        render_as_batch=connection.dialect.name == "sqlite",  # SQLite alters tables by copying them
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def run() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        return
    # Command-line use: `alembic -c migrations/alembic.ini upgrade head` with DASIP_DATABASE_URL or the ini's URL.
    from app.core.config import Settings
    from app.core.db import make_engine

    url = config.get_main_option("sqlalchemy.url") or Settings.from_env().database_url
    engine = make_engine(url)
    with engine.begin() as conn:
        _configure(conn)
    engine.dispose()


if context.is_offline_mode():
    raise SystemExit("offline (--sql) migrations are not supported; run them against a database")
run()
