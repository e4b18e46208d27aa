"""The live studio the browser tests drive (tests/browser/conftest.py starts it): its address, data and people;
a logged-in page on an app served from this process (the `server` fixture), for the rollout pages."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from app.core.config import Settings

PASSWORD = "browser-test-pw"  # every person of PEOPLE logs in with it
PEOPLE = {
    "admin": "admin", "rita": "researcher", "ann": "annotator", "bob": "annotator", "cleo": "annotator", "dave": "annotator",
}
SIMULATED = ("sim-a", "sim-b", "sim-c")


@dataclass
class Live:
    base_url: str
    data_dir: Path
    log_path: Path
    project: str = "pusht"
    tiny: str = "tiny"
    episodes: list[int] = field(default_factory=list)  # episode ids of `project`, in order
    review_frames: list[int] = field(default_factory=list)  # frames put in review by the fixture
    upload_zip: Path | None = None  # a zipped one-episode episode store, for the import page
    tiny_store: Path | None = None  # that episode store itself, for tests that import it into their own project
    settings: Settings | None = None  # the server's: a test may start a job worker on them

    def log_tail(self, n: int = 40) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


@contextmanager
def rollout_page(chromium, server: str, username: str,  # type: ignore[no-untyped-def]
                 password: str = PASSWORD) -> Iterator[tuple[Any, list[str], Callable[[int], None]]]:
    """A logged-in page, the page errors it raised, and open(job_id): the result page, waited until ready."""
    ctx = chromium.new_context(base_url=server, viewport={"width": 1280, "height": 900})
    try:
        assert ctx.request.post("/api/auth/login", data={"username": username, "password": password}).ok
        page = ctx.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))

        def open_result(job_id: int) -> None:
            page.goto(f"/rollouts/{job_id}")
            try:
                page.wait_for_selector("#rollout-app[data-state=ready]", timeout=30000)
            except Exception:
                pytest.fail(f"result page not ready: {errors} {page.locator('#ro-error').inner_text()!r}")

        yield page, errors, open_result
    finally:
        ctx.close()
