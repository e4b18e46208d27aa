"""Browser-test fixtures: a live server (uvicorn subprocess, temp data dir, SQLite) with a small Push-T project,
and Debian's Chromium driven by Playwright (never `playwright install`: FACTS.md); for the tests that run jobs in
this process (an app served from a thread), the job stack's settings on SQLite."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest

from app.core.config import Settings
from app.core.db import forget_databases, get_database, migrate
from tests.support.browser import PASSWORD, PEOPLE, SIMULATED, Live
from tests.support.jobs import job_settings
from tests.support.paths import OUTPUT_DIR, ROOT
from tests.support.pusht_store import PHASE_LETTERS, build_pusht_store


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _seed(settings: Settings, store: Path, tiny_store: Path) -> tuple[list[int], list[int]]:
    """Users, two projects imported through the backend's services, simulated votes and frames in review."""
    from sqlmodel import select

    from app.models import Episode, Frame
    from app.services import imports, projects, users, votes

    migrate(settings)
    db = get_database(settings)
    ids = {name: users.create_user(db, name, role, PASSWORD).id for name, role in PEOPLE.items()}
    sims = [users.create_user(db, name, "annotator", None, simulated=True).id for name in SIMULATED]
    projects.create_project(db, "pusht", title="Push-T (browser tests)", k=3, created_by=ids["admin"])
    imports.import_path(db, settings, "pusht", store, every=5, adaptive=False, created_by=ids["rita"])
    projects.create_project(db, "tiny", title="Tiny (k = 1)", k=1, created_by=ids["admin"])
    imports.import_path(db, settings, "tiny", tiny_store, every=10, adaptive=False, created_by=ids["rita"])

    with db.read() as session:
        project = projects.get_project(session, "pusht")
        episodes = session.exec(select(Episode).where(Episode.project_id == project.id).order_by(Episode.position)).all()
        episode_ids = [e.id for e in episodes]
        frames = {
            e.id: session.exec(select(Frame).where(Frame.episode_id == e.id).order_by(Frame.index)).all() for e in episodes
        }
    # Episodes 2 and 3 get all their votes from simulated people (the agreement page has data); episode 1 stays
    # open for the people in the tests. sim-c mixes up N and C now and then (a confusion to see on the heat map).
    review: list[int] = []
    for e in episode_ids[1:]:
        for n, frame in enumerate(frames[e]):
            truth = frame.phase or "I"
            if n in (2, 5) and e == episode_ids[1]:
                labels = ["N", "C", "unsure"]  # a tie with an "unsure": goes to review
                review.append(frame.id)
            else:
                confused = {"N": "C", "C": "N"}.get(truth, truth) if n % 3 == 0 else truth
                labels = [truth, truth if n % 4 else confused, confused]
            for sim, label in zip(sims, labels, strict=True):
                votes.cast_vote(db, sim, frame.id, label)
    forget_databases()
    assert set(PHASE_LETTERS) >= {"I", "N", "C", "E"}
    return episode_ids, review


@pytest.fixture(scope="session")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    root = tmp_path_factory.mktemp("browser")
    data_dir = root / "data"
    store = build_pusht_store(root / "pusht-store", episodes=3, steps=60)
    tiny_store = build_pusht_store(root / "tiny-store", episodes=1, steps=30, seed=21)
    settings = Settings(
        data_dir=data_dir, database_url=f"sqlite:///{data_dir / 'dasip.db'}", queue_url=f"sqlite:///{data_dir / 'queue.db'}",
        admin_password=None, host="127.0.0.1", port=0, vlm_path=None, demo=False,
    )
    episode_ids, review = _seed(settings, store, tiny_store)
    upload_zip = Path(shutil.make_archive(str(root / "upload"), "zip", root_dir=root, base_dir=tiny_store.name))

    port = _free_port()
    env = {
        **os.environ, "DASIP_DATA_DIR": str(data_dir), "DASIP_DEMO": "0", "DASIP_DATABASE_URL": settings.database_url,
        "DASIP_QUEUE_URL": settings.queue_url, "OMP_NUM_THREADS": "1",
    }
    log_path = root / "server.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "app.main:create_app", "--factory", "--host", "127.0.0.1",
             "--port", str(port), "--log-level", "warning"],
            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
        )
    live = Live(base_url=f"http://127.0.0.1:{port}", data_dir=data_dir, log_path=log_path, episodes=episode_ids,
                review_frames=review, upload_zip=upload_zip, settings=settings, tiny_store=tiny_store)
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                pytest.fail(f"the server exited with {proc.returncode}:\n{live.log_tail()}")
            try:
                if httpx.get(live.base_url + "/login", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"the server did not answer within 60 s:\n{live.log_tail()}")
            time.sleep(0.2)
        yield live
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="session")
def browser(chromium):  # type: ignore[no-untyped-def]
    return chromium  # the suite's one Chromium (tests/conftest.py)


@pytest.fixture
def new_page(browser, live: Live) -> Iterator[Callable[..., object]]:  # type: ignore[no-untyped-def]
    """new_page(user=None) -> a 1280x800 page, logged in as `user` through the login form when given."""
    contexts = []

    def make(user: str | None = None):  # type: ignore[no-untyped-def]
        context = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=live.base_url)
        contexts.append(context)
        page = context.new_page()
        page.set_default_timeout(10_000)
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.js_errors = errors  # type: ignore[attr-defined]
        if user is not None:
            login(page, user)
        return page

    yield make
    for context in contexts:
        context.close()


def login(page, user: str, next_path: str | None = None) -> None:  # type: ignore[no-untyped-def]
    page.goto("/login" + (f"?next={next_path}" if next_path else ""))
    page.fill("#username", user)
    page.fill("#password", PASSWORD)
    page.click("#login-form button[type=submit]")
    page.wait_for_url(lambda url: "/login" not in url)


@pytest.fixture(scope="session")
def output_dir() -> Path:
    OUTPUT_DIR.mkdir(exist_ok=True)
    return OUTPUT_DIR


@pytest.fixture
def settings(_databases: dict[str, str], tmp_path: Path) -> Iterator[Settings]:
    """The job stack on SQLite (tests/support/jobs.py); `db`, `app`, `worker` (tests/conftest.py) build on it."""
    with job_settings("sqlite", _databases, tmp_path) as s:
        yield s


@pytest.fixture
def server(app) -> Iterator[str]:  # type: ignore[no-untyped-def]
    """The test's `app` served by uvicorn in a thread of this process; its base URL."""
    import uvicorn

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not srv.started:
        assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    srv.should_exit = True
    thread.join(10)
