"""The labelling team's tools in Chromium: stuck frames (shown, reassigned, a frame's own k), ...

Each test imports the tiny episode store into a project of its own through the backend's services (the server
reads the same SQLite file), so it does not depend on what the other browser tests did to the shared projects.
"""

from __future__ import annotations

import pytest
from sqlmodel import select

from tests.browser.conftest import Live

pytestmark = pytest.mark.browser


def api(page, path: str) -> dict:  # type: ignore[no-untyped-def]
    response = page.request.get(path)
    assert response.ok, f"GET {path}: {response.status} {response.text()}"
    return response.json()


def _project(live: Live, name: str, k: int = 3) -> list[int]:
    """A new project with the tiny store's frames; returns the frame ids in queue order."""
    from app.core.db import get_database
    from app.models import Frame
    from app.services import imports, projects

    db = get_database(live.settings)
    projects.create_project(db, name, title=name, k=k)
    imports.import_path(db, live.settings, name, live.tiny_store, every=10, adaptive=False)
    with db.read() as session:
        project = projects.get_project(session, name)
        return list(session.exec(select(Frame.id).where(Frame.project_id == project.id).order_by(Frame.seq)).all())


def _users(live: Live) -> dict[str, int]:
    """Active annotator accounts by name (the project's annotators when it lists nobody)."""
    from app.core.db import get_database
    from app.models import User

    with get_database(live.settings).read() as session:
        return {u.name: u.id for u in session.exec(select(User).where(User.is_active, User.role == "annotator")).all()}


def test_stuck_frames_are_shown_exported_reassigned_and_lowered(new_page, live: Live) -> None:
    from app.core.db import get_database
    from app.services import votes

    db = get_database(live.settings)
    frames = _project(live, "stuckp")
    people = _users(live)
    voters = [people["sim-a"], people["sim-b"]]
    for uid in voters + [people["sim-c"]]:
        votes.cast_vote(db, uid, frames[0], "I")  # resolved: something to export
    for fid in frames[1:3]:  # two votes, and every other annotator skipped: stuck
        for uid in voters:
            votes.cast_vote(db, uid, fid, "N")
        for uid in people.values():
            if uid not in voters:
                votes.skip_frame(db, uid, fid)

    page = new_page("rita")
    page.goto("/projects/stuckp")
    page.wait_for_selector('#project-app[data-state="ready"]')
    assert page.is_visible('[data-testid="stuck"]')
    assert "2 frames are stuck" in page.inner_text("#p-stuck")
    page.click('[data-export="jsonl"]')
    toast = page.wait_for_selector(".toast.ok")
    assert "stuck" in toast.inner_text() and "2 stuck" in toast.inner_text()

    page.click("#p-stuck-link")
    page.wait_for_selector('#review-app[data-state="frame"]')
    assert int(page.get_attribute("#frame-img", "data-frame-id")) == frames[1]
    assert page.inner_text("#r-reason") == "stuck"
    assert page.is_visible('[data-testid="stuck-panel"]')
    assert "ann" in page.inner_text("#r-reassign")
    assert page.input_value("#r-lower-k") == "2"
    page.click("#r-lower-btn")  # no reason: the API's message, and the frame stays
    page.wait_for_selector(".toast.error")
    assert "reason" in page.inner_text(".toast.error")
    assert int(page.get_attribute("#frame-img", "data-frame-id")) == frames[1]
    page.fill("#r-lower-reason", "only the simulated annotators can judge these frames")
    page.click("#r-lower-btn")
    page.wait_for_function("() => document.getElementById('r-done').textContent === '1'")
    detail = api(page, f"/api/frames/{frames[1]}")
    assert detail["k"] == 2 and detail["consensus"]["status"] == "resolved"
    assert detail["actions"][-1]["detail"]["reason"] == "only the simulated annotators can judge these frames"

    page.wait_for_function(f"() => document.getElementById('frame-img').dataset.frameId === '{frames[2]}'")
    page.click('[data-reassign="ann"]')
    page.wait_for_function("() => document.getElementById('r-done').textContent === '2'")
    assert "ann" not in api(page, f"/api/frames/{frames[2]}")["skipped_by"]
    assert api(page, "/api/projects/stuckp")["counts"]["stuck"] == 0
    page.goto("/projects/stuckp")
    page.wait_for_selector('#project-app[data-state="ready"]')
    assert not page.is_visible('[data-testid="stuck"]')
    assert page.js_errors == []
