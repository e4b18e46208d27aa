"""The labelling team's tools in Chromium: stuck frames (shown, reassigned, a frame's own k), ...

Each test imports the tiny episode store into a project of its own through the backend's services (the server
reads the same SQLite file), so it does not depend on what the other browser tests did to the shared projects.
"""

from __future__ import annotations

import pytest
from sqlmodel import select

from tests.support.browser import Live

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


def test_project_settings_presets_guidelines_examples_and_who_may_label(new_page, live: Live) -> None:
    from app.core.db import get_database
    from app.services import votes

    frames = _project(live, "setp")
    page = new_page("admin")
    page.goto("/projects/setp")
    page.click("#settings-link")
    page.wait_for_selector('#settings-app[data-state="ready"]')
    assert page.is_enabled('#s-labels tr[data-letter="I"] .s-letter')  # no votes yet: letters can change

    page.select_option("#s-preset", "pusht")
    page.click("#s-apply-preset")
    assert "Does not occur on Push-T" in page.input_value('#s-labels tr[data-letter="G"] .s-desc')
    assert "Push-T" in page.text_content("#s-preview h3")

    # HTML is shown as text in the preview and refused by the API
    page.fill("#s-guidelines", "Watch the disk. <script>window.__owned = 1</script>")
    assert page.locator("#s-preview script").count() == 0 and "<script>" in page.inner_text("#s-preview")
    page.click("#s-save")
    page.wait_for_selector("#s-error:not([hidden])")
    assert "HTML is not allowed" in page.inner_text("#s-error")
    assert api(page, "/api/projects/setp")["guidelines"] == ""
    page.fill("#s-guidelines", "## Look at the disk\n\n- it **touches** the T: C\n- [the task](https://example.org/pusht)")

    page.fill("#s-k", "40")  # the API bounds k (16); then more than the annotators
    page.click("#s-save")
    page.wait_for_selector("#s-error:not([hidden])")
    page.fill("#s-k", "9")
    page.click("#s-save")
    page.wait_for_function("() => document.getElementById('s-error').textContent.includes('only')")
    assert "votes from distinct annotators" in page.inner_text("#s-error")
    page.fill("#s-k", "3")
    page.select_option("#s-rule", "plurality")
    page.fill("#s-share", "40")
    assert "at least 40%" in page.inner_text("#s-rule-text")
    page.select_option("#s-ex-label", "C")
    page.click(f'#s-ex-frames .thumb[data-frame="{frames[1]}"]')
    assert page.locator(f'#s-labels tr[data-letter="C"] .ex[data-frame="{frames[1]}"]').count() == 1
    page.check("#s-who-list")
    for name in ("ann", "bob", "cleo"):
        page.check(f'#s-users label[data-user="{name}"] input')
    page.click("#s-save")
    page.wait_for_selector("#s-saved:not([hidden])")
    saved = api(page, "/api/projects/setp")
    assert saved["consensus"] == {"rule": "plurality", "min_share": 0.4, "text": "plurality: the most votes, at least 40% of them"}
    assert saved["labellers"] == ["ann", "bob", "cleo"] and saved["k"] == 3
    assert saved["labels"][4]["examples"] == [frames[1]] and "Does not occur" in saved["labels"][2]["description"]
    assert saved["guidelines"].startswith("## Look at the disk")

    # once a vote exists the letters are fixed
    people = _users(live)
    votes.cast_vote(get_database(live.settings), people["ann"], frames[0], "I")
    page.reload()
    page.wait_for_selector('#settings-app[data-state="ready"]')
    assert not page.is_enabled('#s-labels tr[data-letter="I"] .s-letter')
    assert "letters are fixed" in page.inner_text("#s-letters-note")

    # annotators read the guidelines and the examples; one not on the list cannot label
    ann = new_page("ann")
    ann.goto("/projects/setp/label")
    ann.wait_for_selector('#label-app[data-state="frame"]')
    ann.click("#btn-guide")
    assert ann.is_visible('[data-testid="guide"]')
    assert ann.text_content("#guide-text h3") == "Look at the disk" and ann.inner_text("#guide-text strong") == "touches"
    assert ann.get_attribute("#guide-text a", "href") == "https://example.org/pusht"
    assert ann.locator('#guide-labels [data-letter="C"] .ex img').count() == 1
    ann.keyboard.press("Escape")
    assert not ann.is_visible('[data-testid="guide"]')
    ann.goto("/projects/setp")
    ann.wait_for_selector('#project-app[data-state="ready"]')
    assert "Look at the disk" in ann.text_content('[data-testid="guidelines"]')
    assert "plurality" in ann.inner_text("#rule-text")
    dave = new_page("dave")
    dave.goto("/projects/setp/label")
    dave.wait_for_selector('#label-app[data-state="error"]')
    assert "not one of the annotators" in dave.inner_text("#stage-error-text")
    for p in (page, ann, dave):
        assert p.js_errors == []


def test_quality_control_spot_check_gold_undo_and_own_agreement(new_page, live: Live) -> None:
    from app.core.db import get_database
    from app.services import votes

    db = get_database(live.settings)
    frames = _project(live, "qcp")
    people = _users(live)
    ann, bob, cleo = people["ann"], people["bob"], people["cleo"]
    for uid, label in zip((ann, bob, cleo), ("I", "N", "unsure"), strict=True):
        votes.cast_vote(db, uid, frames[0], label)  # a tie: in review
    for uid, label in zip((ann, bob, cleo), ("N", "I", "I"), strict=True):
        votes.cast_vote(db, uid, frames[1], label)  # agreed on I: the one frame to spot-check
    for uid, label in zip((ann, bob, cleo), ("N", "N", "I"), strict=True):
        votes.cast_vote(db, uid, frames[2], label)
    from app.models import User

    with db.read() as session:
        rita_id = session.exec(select(User.id).where(User.name == "rita")).one()
    votes.adjudicate(db, rita_id, frames[2], "N")  # decided: not in the spot-check
    rita = new_page("rita")

    rita.goto("/projects/qcp/quality")
    rita.wait_for_selector('#quality-app[data-state="ready"]')
    assert rita.get_attribute("#spot-img", "data-frame-id") == str(frames[1])
    rita.click("#spot-reject")  # a rejection needs a comment
    rita.wait_for_selector(".toast.error")
    assert "comment" in rita.inner_text(".toast.error")
    rita.fill("#spot-comment", "Look again: the disk is still a gap away from the T")
    rita.click("#spot-reject")
    rita.wait_for_selector("#spot-empty:not([hidden])")
    assert api(rita, f"/api/frames/{frames[1]}")["review"]["decision"] == "rejected"

    rita.select_option("#gold-label", "I")  # frames[1] becomes gold with answer I: ann said N
    rita.click(f'#gold-frames .thumb[data-frame="{frames[1]}"]')
    rita.wait_for_selector(f'#gold-table tr[data-frame="{frames[1]}"]')
    rita.reload()
    rita.wait_for_selector('#quality-app[data-state="ready"]')
    assert rita.inner_text('#q-annotators tr[data-user="ann"] .gold-acc') == "0% (1)"
    assert rita.locator(f'#adj-table tr[data-frame="{frames[2]}"]').count() == 1

    # the review queue: the tie, then the rejected frame; a decision is undone with Backspace
    rita.goto("/projects/qcp/review")
    rita.wait_for_selector('#review-app[data-state="frame"]')
    assert rita.get_attribute("#frame-img", "data-frame-id") == str(frames[0])
    rita.keyboard.press("c")
    rita.wait_for_function(f"() => document.getElementById('frame-img').dataset.frameId === '{frames[1]}'")
    assert rita.inner_text("#r-reason") == "rejected"
    assert api(rita, f"/api/frames/{frames[0]}")["consensus"]["method"] == "adjudicated"
    assert rita.is_visible('[data-testid="last-decision"]')
    rita.keyboard.press("Backspace")
    rita.wait_for_function(f"() => document.getElementById('frame-img').dataset.frameId === '{frames[0]}'")
    consensus = api(rita, f"/api/frames/{frames[0]}")["consensus"]
    assert (consensus["status"], consensus["method"]) == ("review", None)
    assert not rita.is_visible('[data-testid="last-decision"]')

    # ann sees her own agreement, her accuracy on check frames, and the reviewer's comment
    page = new_page("ann")
    page.goto("/projects/qcp")
    page.wait_for_selector('#project-app[data-state="ready"]')
    page.wait_for_function("() => document.getElementById('m-gold').textContent !== '–'")
    assert page.inner_text("#m-gold") == "0%" and page.inner_text("#m-agree") == "100%"
    feedback = page.locator(f'#m-feedback .feedback[data-frame="{frames[1]}"]')
    assert "rejected" in feedback.inner_text() and "still a gap away" in feedback.inner_text()
    page.goto("/projects/qcp/label")
    page.wait_for_function("() => document.getElementById('my-agree').textContent === '100%'")
    for p in (rita, page):
        assert p.js_errors == []


def test_enter_plays_the_second_around_the_frame(new_page, live: Live) -> None:
    _project(live, "clipp")
    page = new_page("ann")
    page.goto("/projects/clipp/label")
    page.wait_for_selector('#label-app[data-state="frame"]')
    frame = api(page, f"/api/frames/{page.get_attribute('#frame-img', 'data-frame-id')}")
    requests: list[str] = []
    page.on("request", lambda r: requests.append(r.url) if "/api/episodes/" in r.url else None)

    page.keyboard.press("Enter")
    page.wait_for_selector('#label-app[data-playing="on"]')
    assert page.is_visible('[data-testid="clip"]')
    seen = set()
    for _ in range(30):  # 10 steps a second: a second of playing shows many different steps
        seen.add(int(page.get_attribute("#clip-img", "data-step")))
        page.wait_for_timeout(60)
    clip = [r for r in requests if "/clip?center=" in r]
    assert len(clip) == 1 and f"center={frame['index']}" in clip[0]
    assert len(seen) >= 5 and all(abs(s - frame["index"]) <= 10 for s in seen)
    assert any("/steps/" in r and r.endswith("/image") for r in requests)
    assert page.get_attribute("#frame-img", "data-frame-id") == str(frame["id"])  # the frame itself stays

    page.keyboard.press("Enter")  # again: stop
    page.wait_for_selector('#label-app[data-playing="off"]')
    assert not page.is_visible('[data-testid="clip"]')
    page.keyboard.press("Enter")
    page.wait_for_selector('#label-app[data-playing="on"]')
    old = page.get_attribute("#frame-img", "data-frame-id")
    page.keyboard.press("i")  # a vote while playing: the next frame, and the clip stops
    page.wait_for_function("old => document.getElementById('frame-img').dataset.frameId !== old", arg=old)
    assert page.get_attribute("#label-app", "data-playing") == "off"
    assert api(page, f"/api/frames/{old}")["my_vote"] == "I"
    assert page.locator("#filmstrip .thumb").count() >= 1 and page.locator("#tl-track .cell").count() >= 1
    assert page.js_errors == []
