"""Fixtures of the job tests: two real stacks (tests/support/jobs.py), a labelled toy project, workers as
processes. `db`, `app`, `worker`, `policy_id` and `artifact_id` (tests/conftest.py) build on these settings."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from app.core.config import Settings
from app.core.db import Database
from tests.support.app import make_user, write_toy_store
from tests.support.jobs import WorkerProcess, job_settings, labelled_project

BACKENDS = ["sqlite", pytest.param("postgres-redis", marks=pytest.mark.postgres)]


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def settings(backend: str, _databases: dict[str, str], tmp_path: Path) -> Iterator[Settings]:
    with job_settings(backend, _databases, tmp_path) as s:
        yield s


@pytest.fixture
def researcher(db: Database) -> str:
    return make_user(db, "res", "researcher")


@pytest.fixture(scope="session")
def toy_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four toy episodes of 40 steps (oracle phases I N C E): enough for train / val / test episodes."""
    return write_toy_store(tmp_path_factory.mktemp("toy") / "toy-store", episodes=4, steps=40, size=32)


@pytest.fixture
def toy_project(db: Database, settings: Settings, toy_store: Path) -> str:
    return labelled_project(db, settings, toy_store)


@pytest.fixture
def worker_process(settings: Settings, tmp_path: Path) -> Iterator[Callable[..., WorkerProcess]]:
    procs: list[WorkerProcess] = []

    def start(queues: str = "cpu", workers: int = 1) -> WorkerProcess:
        p = WorkerProcess(settings, tmp_path / f"worker-{len(procs) + 1}.log", queues, workers)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.stop()
