"""Fixtures for the app tests: a fresh database per test on SQLite AND PostgreSQL, a tiny project, API tokens.

PostgreSQL: a throwaway database is created and migrated once per session (`_databases`, tests/conftest.py),
emptied (TRUNCATE) before each test and dropped at the end. SQLite: a migrated file is copied for each test.
`db` and `app` (tests/conftest.py) build on these settings; helpers are in tests/support/app.py.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from app.core.config import Settings
from app.core.db import Database, forget_databases
from tests.support.app import PG_URL, base_settings, empty_postgres, make_user, write_toy_store

BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]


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
    empty_postgres(url)
    yield base_settings(data_dir, url)


@pytest.fixture(scope="session")
def toy_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_toy_store(tmp_path_factory.mktemp("toy") / "toy-store")


@pytest.fixture
def toy_project(db: Database, settings: Settings, toy_store: Path) -> str:
    """Project "toy" (k=3) with 2 episodes of 40 steps; frames every 5th step, no adaptive picks (18 frames)."""
    from app.services.imports import import_path

    import_path(db, settings, "toy", toy_store, every=5, adaptive=False, create=True)
    return "toy"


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
