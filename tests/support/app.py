"""The app under test: throwaway databases (SQLite files, PostgreSQL), accounts with API tokens, test clients and
the toy episode store the app tests import.

Accounts used by API tests get personal API tokens (argon2 hashing costs ~0.1 s a password, so only the login
tests use passwords).
"""

from __future__ import annotations

import dataclasses
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from app.core.config import Settings
from app.core.db import Database, forget_databases, migrate

PG_ADMIN_DSN = os.environ.get("DASIP_TEST_PG", "postgresql://postgres@127.0.0.1:5432/postgres")
PG_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/{name}"


def pg_admin(sql: str) -> None:
    import psycopg

    with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
        conn.execute(sql)


def base_settings(data_dir: Path, url: str) -> Settings:
    return dataclasses.replace(
        Settings.from_env(), data_dir=data_dir, database_url=url, admin_password=None, demo=False,
        queue_url=f"sqlite:///{data_dir / 'queue.db'}",
    )


@contextmanager
def migrated_databases(root: Path) -> Iterator[dict[str, str]]:
    """Migrated databases: {"sqlite": a file to copy per test, "postgres": a throwaway database to empty per
    test}; when PostgreSQL is unusable, "postgres_error" says why. The PostgreSQL database is dropped at the end."""
    out: dict[str, str] = {}
    sqlite_file = root / "template.db"
    migrate(base_settings(root, f"sqlite:///{sqlite_file}"))
    forget_databases()
    out["sqlite"] = str(sqlite_file)
    pg_name = None
    try:
        pg_name = f"dasip_test_{os.getpid()}_{uuid.uuid4().hex[:6]}"
        pg_admin(f'CREATE DATABASE "{pg_name}"')
        migrate(base_settings(root, PG_URL.format(name=pg_name)))
        out["postgres"] = pg_name
    except Exception as exc:  # pragma: no cover - PostgreSQL runs on this machine and in CI
        out["postgres_error"] = repr(exc)
    try:
        yield out
    finally:
        forget_databases()
        if pg_name:
            pg_admin(f'DROP DATABASE IF EXISTS "{pg_name}" WITH (FORCE)')


def empty_postgres(url: str) -> None:
    """Every table emptied, ids restarted: a fresh database for the next test (dropping one costs ~1 s)."""
    from sqlalchemy import text

    import app.models as models

    names = ", ".join(f'"{t.name}"' for t in models.metadata.sorted_tables)
    # Its own engine, not get_database's: the test's Database must be made from the test's settings (its data
    # dir holds the auth epoch of app.core.auth_cache).
    db = Database(url)
    try:
        with db.engine.begin() as conn:
            conn.execute(text(f"TRUNCATE {names} RESTART IDENTITY CASCADE"))
    finally:
        db.dispose()


def make_user(db, name: str, role: str = "annotator", password: str | None = None) -> str:  # type: ignore[no-untyped-def]
    """Create an account; returns a personal API token for it."""
    from app.services import users

    user = users.create_user(db, name, role, password)
    return users.create_token(db, user.id, "test")[0]


def client_for(app, token: str | None = None):  # type: ignore[no-untyped-def]
    """A TestClient that answers 500s instead of raising; with `token`, every request carries it."""
    from fastapi.testclient import TestClient

    client = TestClient(app, raise_server_exceptions=False)
    if token:
        client.headers["Authorization"] = f"Bearer {token}"
    return client


def write_toy_store(path: Path, episodes: int = 2, steps: int = 40, size: int = 32, env: str = "toy") -> Path:
    """A native episode store with oracle phases I(10) N(10) C(15) E(5); every image differs."""
    from policy.episodes import EpisodeWriter

    rng = np.random.default_rng(0)
    phase = np.array([0] * 10 + [1] * 10 + [4] * 15 + [5] * (steps - 35), np.uint8)[:steps]
    with EpisodeWriter(path, attrs={"env": env, "fps": 10, "phase_letters": "INGSCE"}) as w:
        for e in range(episodes):
            img = np.zeros((steps, size, size, 3), np.uint8)
            for t in range(steps):
                img[t, :, :, 0] = (t * 6) % 256
                img[t, :, :, 1] = e * 40
                img[t, t % size, :, 2] = 255
            w.add_episode(
                {
                    "img": img,
                    "state": rng.normal(size=(steps, 2)).astype(np.float32),
                    "action": rng.normal(size=(steps, 2)).astype(np.float32),
                    "phase": phase,
                },
                info={"seed": e, "expert": "toy", "success": True},
            )
    return path
