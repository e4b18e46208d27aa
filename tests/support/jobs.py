"""The job stack under test: settings for a queue of its own with short timings, a labelled toy project, polling
until a job finishes, and a worker run as its own process.

Backends: ``sqlite`` (SQLite app database + huey's SqliteHuey file in the data dir) and ``postgres-redis``
(PostgreSQL app database + RedisHuey on the Redis running here, under queue names of their own that are flushed
afterwards). Timings are short (heartbeat 0.5 s, stale after 5 s) so lost workers are noticed within seconds.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from app.core.config import Settings
from app.core.db import Database, forget_databases
from tests.support.app import PG_URL, base_settings, empty_postgres
from tests.support.paths import ROOT

REDIS_URL = os.environ.get("DASIP_TEST_REDIS", "redis://127.0.0.1:6379/0")
TIMINGS = {"job_heartbeat_s": "0.5", "job_stale_s": "5", "job_poll_s": "0.2"}
ENV_OF = {"job_heartbeat_s": "DASIP_JOB_HEARTBEAT_S", "job_stale_s": "DASIP_JOB_STALE_S", "job_poll_s": "DASIP_JOB_POLL_S",
          "queue_name": "DASIP_QUEUE_NAME", "job_max_attempts": "DASIP_JOB_MAX_ATTEMPTS"}
# Rollout episodes in job tests are cut short: enough control steps for every mode to call the policy and the
# classifier.
MAX_STEPS = 16


def forget_stack() -> None:
    """Drop the cached queues and databases, so the next settings get fresh ones."""
    from app.jobs.queues import forget_queues

    forget_queues()
    forget_databases()


@contextmanager
def job_settings(backend: str, databases: dict[str, str], tmp_path: Path) -> Iterator[Settings]:
    """Settings of one job test: a copy of the migrated SQLite file, or the emptied PostgreSQL database with a
    Redis queue; a queue name of its own (flushed afterwards on Redis) and short timings."""
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    extra = {**TIMINGS, "queue_name": f"dasiptest-{uuid.uuid4().hex[:10]}"}
    if backend == "sqlite":
        shutil.copyfile(databases["sqlite"], data_dir / "dasip.db")
        s = base_settings(data_dir, f"sqlite:///{data_dir / 'dasip.db'}")
    else:
        if "postgres" not in databases:
            pytest.fail(f"PostgreSQL is not usable: {databases.get('postgres_error')}")
        url = PG_URL.format(name=databases["postgres"])
        empty_postgres(url)
        s = dataclasses.replace(base_settings(data_dir, url), queue_url=REDIS_URL)
    s = dataclasses.replace(s, extra=extra, vlm_path=None)  # tests name their model; DASIP_VLM_PATH is ignored
    yield s
    if backend != "sqlite":
        from app.jobs.queues import QUEUES, get_queue

        for q in QUEUES:
            get_queue(s, q).storage.flush_queue()  # only this test's queue names
    forget_stack()


def labelled_project(db: Database, settings: Settings, store: Path, name: str = "toy", every: int = 2) -> str:
    """A k = 1 project from the store, every frame voted by one simulated annotator (90 % accurate)."""
    from app.services.imports import import_path
    from app.services.projects import create_project
    from app.services.simulate import simulate_annotators

    create_project(db, name, k=1)
    import_path(db, settings, name, store, every=every, adaptive=False)
    simulate_annotators(db, name, users=1, accuracy=0.9, seed=1)
    return name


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


def wait_job_dir_removed(settings: Settings, job_id: int, timeout: float = 60.0) -> None:
    """Wait for a finished job's folder to go. The executor removes it after it records the final status (the
    folder may belong to a worker that took the job over until then), so a test that saw the status finished
    can still find the folder for a moment, longer on a loaded machine."""
    folder = settings.jobs_dir / str(job_id)
    wait_for(lambda: not folder.exists(), timeout, what=f"the folder of job {job_id} to be removed")


def log_text(db: Database, job_id: int) -> str:
    from app.jobs.service import get_job

    return "\n".join(line["text"] for line in get_job(db, job_id, log_limit=2000)["log"])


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


def worse_artifact(db: Database, settings: Settings, src: Path, name: str = "worse cnn") -> str:
    """A registry copy of `src` whose row says 50 % held-out accuracy against a 61.5 % majority baseline."""
    from app.models import Artifact
    from app.services.artifacts import new_artifact_id, summarize_metrics
    from classifiers.artifact import read_manifest

    art_id = new_artifact_id()
    dest = settings.artifacts_dir / art_id
    settings.artifacts_dir.mkdir(parents=True, exist_ok=True)
    shutil.copytree(src, dest)
    manifest = read_manifest(dest)
    metrics = summarize_metrics(manifest.metrics) | {"accuracy": 0.5, "baseline_accuracy": 0.615,
                                                     "baseline_label": "C"}
    with db.write() as session:
        session.add(Artifact(id=art_id, kind=manifest.kind, name=name, path=f"artifacts/{art_id}", env="pusht",
                             classes=list(manifest.classes), metrics=metrics, mapping_version=1))
    return art_id
