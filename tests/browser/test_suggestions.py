"""Machine suggestions in Chromium: the labelling page shows the machine label only after the vote when the
project says "after", and before it when a researcher switches the setting on the suggester page."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlmodel import select

from tests.support.browser import Live

pytestmark = pytest.mark.browser
ROOT = Path(__file__).resolve().parents[2]


def _project_with_suggestions(live: Live, name: str) -> tuple[list[int], str]:
    """A project labelled I N C E (the committed Push-T CNN's classes) with the tiny store's frames, that CNN
    attached as its suggester, and a suggestion "C" (83 %) on every frame, as the suggest job writes them."""
    from app.core.db import get_database
    from app.models import Frame, Suggestion
    from app.services import imports, projects, suggestions
    from app.services.artifacts import import_artifact

    db = get_database(live.settings)
    projects.create_project(db, name, title=name, k=3, labels=[{"letter": x, "name": n} for x, n in zip("INCE", ["Initial", "Near", "Contact", "End"], strict=True)])
    imports.import_path(db, live.settings, name, live.tiny_store, every=10, adaptive=False)
    art = import_artifact(db, live.settings, ROOT / "checkpoints" / "pusht_cnn", name="pusht cnn (browser test)")["id"]
    suggestions.update_suggester(db, live.settings, name, None, artifact=art, display="after")
    with db.write() as session:
        project = projects.get_project(session, name)
        frames = list(session.exec(select(Frame.id).where(Frame.project_id == project.id).order_by(Frame.seq)).all())
        for fid in frames:
            session.add(Suggestion(frame_id=fid, source="artifact", project_id=project.id, label="C", confidence=0.83,
                                   margin=0.7, uncertainty=0.17, probs={"C": 0.83}, artifact_id=art))
    return frames, art


def test_suggestion_after_the_vote_then_before_it(new_page, live: Live) -> None:
    frames, art = _project_with_suggestions(live, "suggp")
    page = new_page("ann")
    page.goto("/projects/suggp/label")
    page.wait_for_selector('#label-app[data-state="frame"]')
    first = page.get_attribute("#frame-img", "data-frame-id")
    assert int(first) in frames
    assert not page.is_visible('[data-testid="suggestion"]')  # "after": nothing before the vote
    assert page.locator(".label-btn.machine-pick").count() == 0
    page.keyboard.press("i")
    page.wait_for_function("old => document.getElementById('frame-img').dataset.frameId !== old", arg=first)
    last = page.wait_for_selector('[data-testid="last-suggestion"]', state="visible")
    assert "you said Initial" in last.inner_text() and "machine label C" in last.inner_text()
    assert "83%" in last.inner_text() and last.get_attribute("data-frame") == first
    assert not page.is_visible('[data-testid="suggestion"]')  # the new frame: not voted yet, still hidden
    page.click(f'#tl-track .cell[data-frame="{first}"]')  # revisit the voted frame: its machine label shows
    page.wait_for_function("f => document.getElementById('frame-img').dataset.frameId === f", arg=first)
    page.wait_for_selector('[data-testid="suggestion"]', state="visible")
    assert "machine label C · Contact" in page.inner_text('[data-testid="suggestion"]')

    # a researcher shows suggestions before the vote, on the suggester page
    rita = new_page("rita")
    rita.goto("/projects/suggp/suggester")
    rita.wait_for_selector('#suggester-app[data-state="ready"]')
    assert rita.input_value("#g-artifact") == art and rita.input_value("#g-display") == "after"
    assert rita.locator("#g-table tbody tr").count() == len(frames)
    rita.select_option("#g-display", "before")
    rita.click("#g-save")
    rita.wait_for_selector('#suggester-app[data-state="saved"]')
    assert rita.js_errors == []

    page.goto("/projects/suggp/label")
    page.wait_for_selector('#label-app[data-state="frame"]')
    current = page.get_attribute("#frame-img", "data-frame-id")
    assert current != first
    badge = page.wait_for_selector('[data-testid="suggestion"]', state="visible")
    assert "machine label C" in badge.inner_text() and "83%" in badge.inner_text()
    assert page.get_attribute('.label-btn.machine-pick', "data-label") == "C"
    # the suggestion is no vote: the frame has none until the annotator's own
    detail = page.request.get(f"/api/frames/{current}").json()
    assert detail["n_votes"] == 0 and detail["my_vote"] is None
    assert page.js_errors == []

    # the agreement page compares the annotators with the machine (ann's one vote, I, against C)
    rita.goto("/projects/suggp/agreement")
    rita.wait_for_selector('#agreement-app[data-state="ready"]', timeout=60_000)  # the report imports statsmodels
    assert rita.js_errors == [] and not rita.is_visible("#a-error")
    card = rita.wait_for_selector('[data-testid="suggester-agreement"]', state="visible")
    assert f"{len(frames)} frames have a suggestion" in card.inner_text() and "anchored" in card.inner_text()
    assert rita.inner_text('#sg-annotators tr[data-user="ann"]').split() == ["ann", "1", "0.0%"]
    assert rita.js_errors == []


def test_difficulty_labels_imported_on_the_page_show_as_the_policy_signal(new_page, live: Live, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A researcher imports a `dasip difficulty label` file on the suggester page; annotators then see its label
    before their vote, named as the policy's difficulty signal; detaching removes it."""
    from app.core.db import get_database
    from app.services import imports, projects
    from policy.runtime.difficulty import write_labels
    from tests.support.difficulty import toy_labels

    db = get_database(live.settings)
    projects.create_project(db, "diffp", title="diffp", k=3, labels=[
        {"letter": "L", "name": "Low budget"}, {"letter": "H", "name": "High budget"}])
    imports.import_path(db, live.settings, "diffp", live.tiny_store, every=10, adaptive=False)
    json_path, _ = write_labels(toy_labels(store=live.tiny_store.name, env="pusht", episodes=1, steps=30),
                                tmp_path / "labels")

    rita = new_page("rita")
    rita.goto("/projects/diffp/suggester")
    rita.wait_for_selector('#suggester-app[data-state="ready"]')
    rita.set_input_files("#d-file", str(json_path))
    rita.click("#d-import")
    rita.wait_for_selector('#suggester-app[data-state="imported"]')
    state = rita.inner_text('[data-testid="difficulty-state"]')
    assert "difficulty labels of labels.json (env pusht, 1:euler:ode vs 25:euler:ode:euler, H: gain above 0.02)" in state
    assert "of 30 rows matched a frame" in state and rita.is_visible("#d-detach")
    rita.wait_for_function("() => document.querySelectorAll('#g-table tbody tr').length > 0")
    assert rita.input_value("#g-artifact") == ""
    rita.select_option("#g-display", "before")
    rita.click("#g-save")
    rita.wait_for_selector('#suggester-app[data-state="saved"]')
    assert "difficulty labels of labels.json" in rita.inner_text('[data-testid="difficulty-state"]')  # kept

    page = new_page("ann")
    page.goto("/projects/diffp/label")
    page.wait_for_selector('#label-app[data-state="frame"]')
    badge = page.wait_for_selector('[data-testid="suggestion"]', state="visible")
    assert badge.get_attribute("data-source") == "difficulty" and "policy's difficulty signal" in badge.get_attribute("title")
    assert badge.inner_text().endswith("machine label L · Low budget from the policy's difficulty signal (100% of its seeds agree)")
    assert page.js_errors == []

    rita.click("#d-detach")
    rita.wait_for_function("() => document.getElementById('d-detach').hidden")
    assert rita.inner_text('[data-testid="difficulty-state"]') == ""
    page.reload()
    page.wait_for_selector('#label-app[data-state="frame"]')
    assert not page.is_visible('[data-testid="suggestion"]')
    assert rita.js_errors == [] and page.js_errors == []


def test_the_disagreement_order_asks_for_a_committee_on_the_suggester_page(new_page, live: Live) -> None:
    frames, _art = _project_with_suggestions(live, "suggd")  # the committed CNN: trained without a committee
    rita = new_page("rita")
    rita.goto("/projects/suggd/suggester")
    rita.wait_for_selector('#suggester-app[data-state="ready"]')
    assert rita.input_value("#g-committee") == "1" and "trained without a committee" in rita.inner_text("#g-artifact-note")
    assert rita.locator("#g-table thead th").all_inner_texts()[4].lower() == "disagreement"
    rita.select_option("#g-order", "disagreement")
    rita.click("#g-save")
    error = rita.wait_for_selector("#g-error", state="visible")
    assert "committee" in error.inner_text() and "2 or more" in error.inner_text()
    assert rita.request.get("/api/projects/suggd/suggester").json()["queue_order"] == "breadth-first"  # not saved
    rita.fill("#g-committee", "3")
    rita.click("#g-save")
    rita.wait_for_selector('#suggester-app[data-state="saved"]')
    assert not rita.is_visible("#g-error")
    state = rita.request.get("/api/projects/suggd/suggester").json()
    assert state["queue_order"] == "disagreement" and state["committee"] == 3
    rita.wait_for_function("() => document.getElementById('g-table-title').textContent === 'Most disputed frames'")
    assert rita.locator("#g-table tbody tr").count() == len(frames)
    assert rita.js_errors == []
