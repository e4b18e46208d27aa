"""Fixtures for the app tests: a fresh database per test on SQLite AND PostgreSQL, tiny datasets, API clients.

PostgreSQL: a throwaway database is created and migrated once per session, emptied (TRUNCATE) before each test and
dropped at the end. SQLite: a migrated file is copied for each test. Accounts used by API tests get personal API tokens
(argon2 hashing costs ~0.1 s a password, so only the login tests use passwords).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from app.core.config import Settings
from app.core.db import Database, forget_databases, get_database, migrate

PG_ADMIN_DSN = os.environ.get("DASIP_TEST_PG", "postgresql://postgres@127.0.0.1:5432/postgres")
PG_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]


def pg_admin(sql: str) -> None:
    import psycopg

    with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
        conn.execute(sql)


def base_settings(data_dir: Path, url: str) -> Settings:
    return dataclasses.replace(
        Settings.from_env(), data_dir=data_dir, database_url=url, admin_password=None, demo=False,
        queue_url=f"sqlite:///{data_dir / 'queue.db'}",
    )


@pytest.fixture(scope="session")
def _databases(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """Migrated databases: {"sqlite": a file to copy per test, "postgres": a throwaway database, emptied per test}."""
    out: dict[str, str] = {}
    root = tmp_path_factory.mktemp("db-templates")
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
    yield out
    forget_databases()
    if pg_name:
        pg_admin(f'DROP DATABASE IF EXISTS "{pg_name}" WITH (FORCE)')


def _empty_postgres(url: str) -> None:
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


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def settings(backend: str, _databases: dict[str, str], tmp_path: Path) -> Iterator[Settings]:
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    if backend == "sqlite":
        shutil.copyfile(_databases["sqlite"], data_dir / "dasip.db")
        yield base_settings(data_dir, f"sqlite:///{data_dir / 'dasip.db'}")
        forget_databases()
        return
    if "postgres" not in _databases:
        pytest.fail(f"PostgreSQL is not usable: {_databases.get('postgres_error')}")
    url = PG_URL.format(name=_databases["postgres"])
    forget_databases()  # a fresh Database object: no pooled state or caches from the previous test
    _empty_postgres(url)
    yield base_settings(data_dir, url)


@pytest.fixture
def db(settings: Settings) -> Database:
    return get_database(settings)


@pytest.fixture
def app(settings: Settings):  # type: ignore[no-untyped-def]
    from app.main import create_app

    return create_app(settings)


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


@pytest.fixture(scope="session")
def toy_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_toy_store(tmp_path_factory.mktemp("toy") / "toy-store")


@pytest.fixture
def toy_project(db: Database, settings: Settings, toy_store: Path) -> str:
    """Project "toy" (k=3) with 2 episodes of 40 steps; frames every 5th step, no adaptive picks (18 frames)."""
    from app.services.imports import import_path

    import_path(db, settings, "toy", toy_store, every=5, adaptive=False, create=True)
    return "toy"


def make_user(db: Database, name: str, role: str = "annotator", password: str | None = None) -> str:
    """Create an account; returns a personal API token for it."""
    from app.services import users

    user = users.create_user(db, name, role, password)
    return users.create_token(db, user.id, "test")[0]


def client_for(app, token: str | None = None):  # type: ignore[no-untyped-def]
    from fastapi.testclient import TestClient

    client = TestClient(app, raise_server_exceptions=False)
    if token:
        client.headers["Authorization"] = f"Bearer {token}"
    return client


@pytest.fixture
def tokens(db: Database) -> dict[str, str]:
    """admin, researcher and three annotators a1..a3, by name -> API token."""
    return {
        "admin": make_user(db, "boss", "admin"),
        "researcher": make_user(db, "res", "researcher"),
        "a1": make_user(db, "a1"),
        "a2": make_user(db, "a2"),
        "a3": make_user(db, "a3"),
    }
