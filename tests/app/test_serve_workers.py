"""`dasip serve --workers 2` for real: two server processes under one supervisor and ONE embedded job worker;
a token revoked and a role changed by another process (this test, as a CLI command would) take effect in every
server process at the next request."""

from __future__ import annotations

import importlib.util
import sys
import threading
from pathlib import Path

import httpx
import pytest
from sqlmodel import select

from app.core.db import forget_databases, get_database, migrate
from app.models import JobWorker
from app.services import users
from tests.support.app import base_settings, make_user

_spec = importlib.util.spec_from_file_location(
    "labelling_load", Path(__file__).resolve().parents[2] / "bench" / "labelling_load.py"
)
load = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = load
_spec.loader.exec_module(load)

CONNECTIONS = 8  # separate connections, so that both server processes answer some of them


def _codes(url: str, token: str, path: str) -> list[int]:
    """GET `path` on CONNECTIONS fresh connections at once, three times each."""
    codes: list[int] = []

    def one() -> None:
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=60) as c:
            codes.extend(c.get(path).status_code for _ in range(3))

    threads = [threading.Thread(target=one) for _ in range(CONNECTIONS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return codes


@pytest.fixture
def data_settings(tmp_path: Path):  # type: ignore[no-untyped-def]
    settings = base_settings(tmp_path / "data", f"sqlite:///{tmp_path / 'data' / 'dasip.db'}")
    migrate(settings)
    yield settings
    forget_databases()


def test_two_server_processes_share_one_job_worker_and_see_revocations(data_settings) -> None:
    settings = data_settings
    db = get_database(settings)
    ann, rita = make_user(db, "ann"), make_user(db, "rita")
    make_user(db, "boss", "admin")
    env = {"DASIP_DATA_DIR": str(settings.data_dir), "DASIP_DATABASE_URL": settings.database_url,
           "DASIP_QUEUE_URL": settings.queue_url, "DASIP_DEMO": "0", "DASIP_ADMIN_PASSWORD": "admin-password-for-tests"}
    with load.live_server(env, workers=2, job_worker=True) as server:
        health = _wait_for_job_worker(server.url)
        assert health["status"] == "ok" and health["job_workers"] == 1, health
        commands = [" ".join(p.cmdline()) for p in server.processes()]
        assert sum("app.jobs worker" in c for c in commands) == 1, commands
        assert sum("multiprocessing.spawn" in c for c in commands) == 2, commands
        with db.read() as s:
            live = s.exec(select(JobWorker).where(JobWorker.stopped_at.is_(None))).all()
        assert len(live) == 1, live

        assert set(_codes(server.url, ann, "/api/auth/me")) == {200}
        token_id = users.list_tokens(db, next(u.id for u in users.list_users(db) if u.name == "ann"))[0].id
        users.revoke_token(db, token_id)
        assert set(_codes(server.url, ann, "/api/auth/me")) == {401}

        assert set(_codes(server.url, rita, "/api/users")) == {403}
        users.update_user(db, next(u.id for u in users.list_users(db) if u.name == "rita"), role="admin")
        assert set(_codes(server.url, rita, "/api/users")) == {200}


def _wait_for_job_worker(url: str, timeout: float = 300.0) -> dict:
    """The embedded worker is a child process that needs a while to import and register."""
    import time

    deadline = time.monotonic() + timeout
    while True:
        body = httpx.get(f"{url}/api/health", timeout=30).json()
        if body["job_workers"] >= 1 or time.monotonic() > deadline:
            time.sleep(2.0)  # a second worker would register about then too; health answers are a second old
            return httpx.get(f"{url}/api/health", timeout=30).json() if body["job_workers"] else body
        time.sleep(0.5)
