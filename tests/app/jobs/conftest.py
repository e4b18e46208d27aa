"""Fixtures of the job tests: two real stacks, a labelled toy project, workers in this process or as processes.

Backends: ``sqlite`` (SQLite app database + huey's SqliteHuey file in the data dir) and ``postgres-redis``
(PostgreSQL app database + RedisHuey on the Redis running here, under queue names of their own that are flushed
afterwards). Timings are short (heartbeat 0.5 s, stale after 5 s) so lost workers are noticed within seconds.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from app.core.config import Settings
from app.core.db import Database, forget_databases, get_database
from app.jobs.worker import preload_triton
from tests.app.conftest import (  # noqa: F401
    PG_URL,
    _databases,
    _empty_postgres,
    base_settings,
    client_for,
    make_user,
    write_toy_store,
)

ROOT = Path(__file__).resolve().parents[3]
# Conftests load at collection, before any test renders with MuJoCo: triton imported after OSMesa segfaults
# (app.jobs.worker.preload_triton), and these tests import torchvision.
preload_triton()
REDIS_URL = os.environ.get("DASIP_TEST_REDIS", "redis://127.0.0.1:6379/0")
TIMINGS = {"job_heartbeat_s": "0.5", "job_stale_s": "5", "job_poll_s": "0.2"}
ENV_OF = {"job_heartbeat_s": "DASIP_JOB_HEARTBEAT_S", "job_stale_s": "DASIP_JOB_STALE_S", "job_poll_s": "DASIP_JOB_POLL_S",
          "queue_name": "DASIP_QUEUE_NAME", "job_max_attempts": "DASIP_JOB_MAX_ATTEMPTS"}
BACKENDS = ["sqlite", pytest.param("postgres-redis", marks=pytest.mark.postgres)]


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return request.param


def _forget() -> None:
    from app.jobs.queues import forget_queues

    forget_queues()
    forget_databases()


@pytest.fixture
def settings(backend: str, _databases: dict[str, str], tmp_path: Path) -> Iterator[Settings]:  # noqa: F811
    import shutil

    data_dir = tmp_path / "data"
    data_dir.mkdir()
    name = f"dasiptest-{uuid.uuid4().hex[:10]}"
    extra = {**TIMINGS, "queue_name": name}
    if backend == "sqlite":
        shutil.copyfile(_databases["sqlite"], data_dir / "dasip.db")
        s = base_settings(data_dir, f"sqlite:///{data_dir / 'dasip.db'}")
    else:
        if "postgres" not in _databases:
            pytest.fail(f"PostgreSQL is not usable: {_databases.get('postgres_error')}")
        url = PG_URL.format(name=_databases["postgres"])
        _empty_postgres(url)
        s = dataclasses.replace(base_settings(data_dir, url), queue_url=REDIS_URL)
    s = dataclasses.replace(s, extra=extra, vlm_path=None)  # tests name their model; DASIP_VLM_PATH is ignored
    yield s
    if backend != "sqlite":
        from app.jobs.queues import QUEUES, get_queue

        for q in QUEUES:
            get_queue(s, q).storage.flush_queue()  # only this test's queue names
    _forget()


@pytest.fixture
def db(settings: Settings) -> Database:
    return get_database(settings)


@pytest.fixture
def app(settings: Settings):  # type: ignore[no-untyped-def]
    from app.main import create_app

    return create_app(settings)


@pytest.fixture
def researcher(db: Database) -> str:
    return make_user(db, "res", "researcher")


@pytest.fixture(scope="session")
def toy_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four toy episodes of 40 steps (oracle phases I N C E): enough for train / val / test episodes."""
    return write_toy_store(tmp_path_factory.mktemp("toy") / "toy-store", episodes=4, steps=40, size=32)


def labelled_project(db: Database, settings: Settings, store: Path, name: str = "toy", every: int = 2) -> str:
    """A k = 1 project from the store, every frame voted by one simulated annotator (90 % accurate)."""
    from app.services.imports import import_path
    from app.services.projects import create_project
    from app.services.simulate import simulate_annotators

    create_project(db, name, k=1)
    import_path(db, settings, name, store, every=every, adaptive=False)
    simulate_annotators(db, name, users=1, accuracy=0.9, seed=1)
    return name


@pytest.fixture
def toy_project(db: Database, settings: Settings, toy_store: Path) -> str:
    return labelled_project(db, settings, toy_store)


def wait_for(predicate: Callable[[], Any], timeout: float = 120.0, every: float = 0.2,
             what: str | Callable[[], str] = "condition") -> Any:
    """Poll until predicate() is truthy; fails the test with `what` (or what()) after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what() if callable(what) else what}")


def wait_finished(db: Database, job_id: int, timeout: float = 180.0) -> dict[str, Any]:
    from app.jobs.service import get_job

    return wait_for(lambda: (j := get_job(db, job_id, log_after=None))["finished"] and j, timeout,
                    what=f"job {job_id} to finish")


def log_text(db: Database, job_id: int) -> str:
    from app.jobs.service import get_job

    return "\n".join(line["text"] for line in get_job(db, job_id, log_limit=2000)["log"])


@pytest.fixture
def worker(settings: Settings) -> Iterator[Callable[..., Any]]:
    """Start in-process workers (the real Worker class and threads); all are stopped at the end."""
    from app.jobs.worker import Worker

    started: list[Worker] = []

    def start(**kwargs: Any) -> Worker:
        w = Worker(settings, kwargs.pop("queues", ["cpu"]), **kwargs).start()
        started.append(w)
        return w

    yield start
    for w in started:
        w.stop(timeout=60)


class WorkerProcess:
    """`python -m app.jobs worker` as its own process (what `dasip worker` runs), for kill -9."""

    def __init__(self, settings: Settings, log_path: Path, queues: str = "cpu", workers: int = 1) -> None:
        env = {**os.environ, "DASIP_DATA_DIR": str(settings.data_dir), "DASIP_DATABASE_URL": settings.database_url,
               "DASIP_QUEUE_URL": settings.queue_url, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        for key, value in settings.extra.items():
            if key in ENV_OF:
                env[ENV_OF[key]] = str(value)
        self.log_path = log_path
        self._log = open(log_path, "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "app.jobs", "worker", "--queues", queues, "--workers",
                                      str(workers)],
                                     cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def kill9(self) -> None:
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(30)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()

    def output(self) -> str:
        return self.log_path.read_text(errors="replace")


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


def api_client(app, token: str):  # type: ignore[no-untyped-def]
    return client_for(app, token)
