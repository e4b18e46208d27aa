"""The policy's difficulty labels as a project's suggester: rows matched to frames by episode and step, the seeds'
share as confidence, shown under the display rule as the policy's signal, never a vote, in the agreement report;
one suggester at a time (an artifact and the difficulty labels replace each other); refusals leave nothing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from sqlmodel import func, select

from app.core.config import Settings
from app.core.db import Database
from app.jobs.executor import execute_job
from app.models import Episode, Frame, Job, Suggester, Suggestion, Vote
from app.services import projects, votes
from app.services.artifacts import import_artifact
from app.services.imports import import_path
from app.services.users import user_for_token
from policy.runtime.difficulty import write_labels
from tests.support.app import client_for
from tests.support.difficulty import toy_labels

ROOT = Path(__file__).resolve().parents[2]
PUSHT_CNN = ROOT / "checkpoints" / "pusht_cnn"  # classes I N C E


def _project(db: Database, settings: Settings, store: Path, name: str, letters: str) -> str:
    projects.create_project(db, name, labels=[{"letter": x} for x in letters], k=3)
    import_path(db, settings, name, store, every=5, adaptive=False)
    return name


@pytest.fixture
def lh(db: Database, settings: Settings, toy_store: Path) -> str:
    """Project "lh" labelled L and H (the difficulty labels), the toy store's 18 frames (every 5th step)."""
    return _project(db, settings, toy_store, "lh", "LH")


def _body(doc: dict, **extra) -> dict:  # type: ignore[type-arg]
    """What the suggester page sends: the document's fields the server reads, and the options."""
    keep = ("format", "format_version", "env", "store", "checkpoint", "measure", "rule")
    rows = [{k: r[k] for k in ("episode_name", "step", "label", "soft_H", "phase_budget")} for r in doc["rows"]]
    return {**{k: doc[k] for k in keep}, "rows": rows, **extra}


def _by_step(db: Database, project: str) -> dict[tuple[int, int], Suggestion]:
    """(episode source index, step) -> the frame's stored suggestion."""
    with db.read() as session:
        p = projects.get_project(session, project)
        rows = session.exec(select(Suggestion, Episode.source_index, Frame.index)
                            .join(Frame, Frame.id == Suggestion.frame_id).join(Episode, Episode.id == Frame.episode_id)
                            .where(Suggestion.project_id == p.id)).all()
    return {(e, i): s for s, e, i in rows}


def test_difficulty_labels_suggest_matched_frames_with_the_seeds_share(app, db, tokens, lh, tmp_path) -> None:  # type: ignore[no-untyped-def]
    research = client_for(app, tokens["researcher"])
    doc = toy_labels()  # every step of both episodes: 80 rows, 18 of them the project's frames
    json_path, _csv = write_labels(doc, tmp_path / "labels")
    sent = json.loads(json_path.read_text())
    r = research.post("/api/projects/lh/suggester/difficulty", json=_body(sent, file="labels.json", display="before"))
    assert r.status_code == 200, r.text
    res = r.json()
    assert (res["rows"], res["episodes"], res["matched"], res["unmatched"], res["unmapped"], res["written"],
            res["frames"]) == (80, 2, 18, 62, 0, 18, 18)
    state = res["suggester"]
    assert state["source"] == "difficulty" and state["artifact"] is None and state["suggestions"] == 18
    assert state["display"] == "before"
    d = state["difficulty"]
    assert (d["file"], d["env"], d["store"], d["cheap"], d["costly"], d["horizon"], d["threshold"], d["map"]) == (
        "labels.json", "toy", "toy-store", "1:euler:ode", "25:euler:ode:euler", 16, 0.02, {"L": "L", "H": "H"})

    got = _by_step(db, "lh")
    assert len(got) == 18 and {s.source for s in got.values()} == {"difficulty"}
    assert {s.artifact_id for s in got.values()} == {None}
    # contact, both seeds gain: H for sure; contact, one seed of two: H at 0.5; a quiet step: L for sure
    assert (got[0, 20].label, got[0, 20].confidence, got[0, 20].margin) == ("H", 1.0, 1.0)
    assert (got[1, 25].label, got[1, 25].confidence, got[1, 25].probs) == ("H", 0.5, {"H": 0.5, "L": 0.5})
    assert (got[0, 15].label, got[0, 15].confidence, got[0, 15].probs) == ("L", 0.5, {"L": 0.5, "H": 0.5})
    assert (got[0, 5].label, got[0, 5].confidence, got[0, 5].probs) == ("L", 1.0, {"L": 1.0, "H": 0.0})
    assert got[0, 25].uncertainty == pytest.approx(0.5) and got[0, 5].uncertainty == 0.0

    # the uncertainty order serves a frame the seeds disagree on first
    assert research.put("/api/projects/lh/suggester", json={"queue_order": "uncertainty"}).status_code == 200
    half = {s.frame_id for s in got.values() if s.confidence == 0.5}
    assert client_for(app, tokens["a2"]).get("/api/projects/lh/next").json()["id"] in half
    research.put("/api/projects/lh/suggester", json={"queue_order": "breadth-first"})

    # annotators see it as the policy's signal, before their vote (the project's choice here); never a vote
    a1 = client_for(app, tokens["a1"])
    nxt = a1.get("/api/projects/lh/next").json()
    assert nxt["suggestion"]["source"] == "difficulty" and nxt["suggestion"]["machine"]
    assert nxt["suggestion"]["display"] == "before" and nxt["suggestion"]["artifact_id"] is None
    with db.read() as session:
        assert session.exec(select(func.count()).select_from(Vote)).one() == 0
        assert session.exec(select(func.sum(Frame.n_votes))).one() == 0
        contact = session.get(Suggestion, (got[0, 20].frame_id, "difficulty")).frame_id
    ids = [user_for_token(db, tokens[n]).id for n in ("a1", "a2", "a3")]
    for uid, label in zip(ids, ["H", "H", "L"], strict=True):
        votes.cast_vote(db, uid, contact, label)
    report = research.get("/api/projects/lh/agreement").json()["suggester"]
    assert report["source"] == "difficulty" and report["frames_with_suggestion"] == 18
    assert report["vs_consensus"] == 1.0 and report["vs_consensus_frames"] == 1
    assert report["vs_oracle"] is None  # an L/H suggester says nothing about the phase letters
    assert {a["user"]: a["agreement"] for a in report["annotators"]} == {"a1": 1.0, "a2": 1.0, "a3": 0.0}
    listed = research.get("/api/projects/lh/suggestions").json()
    assert listed["source"] == "difficulty" and len(listed["suggestions"]) == 18
    assert listed["suggestions"][0]["confidence"] == 0.5  # most uncertain first

    # a second import replaces the rows; detaching removes them
    again = research.post("/api/projects/lh/suggester/difficulty", json=_body(sent)).json()
    assert again["written"] == 18 and again["suggester"]["display"] == "before"
    with db.read() as session:
        assert session.exec(select(func.count()).select_from(Suggestion)).one() == 18
    r = research.delete("/api/projects/lh/suggester/difficulty")
    assert r.status_code == 200 and r.json()["source"] == "artifact" and r.json()["difficulty"] is None
    with db.read() as session:
        assert session.exec(select(func.count()).select_from(Suggestion)).one() == 0
    assert a1.get("/api/projects/lh/next").json()["suggestion"] is None


def test_a_map_names_a_phase_project_letter_for_the_phase_budget(app, db, settings, tokens, toy_store) -> None:  # type: ignore[no-untyped-def]
    """Letters I N C P E, P: pushing where the costly triple does better. C+ -> P, C- -> C; other rows unmapped."""
    _project(db, settings, toy_store, "incpe", "INCPE")
    research = client_for(app, tokens["researcher"])
    r = research.post("/api/projects/incpe/suggester/difficulty", json=_body(toy_labels(), map={"C+": "P", "C-": "C"}))
    assert r.status_code == 200, r.text
    res = r.json()
    with db.read() as session:
        contact = session.exec(select(func.count()).select_from(Frame).where(Frame.index.in_([20, 25, 30]))).one()
    assert res["matched"] == 18 and res["written"] == contact == 6 and res["unmapped"] == 12
    got = _by_step(db, "incpe")
    assert (got[0, 25].label, got[0, 25].confidence, got[0, 25].probs) == ("P", 0.5, {"P": 0.5, "C": 0.5})
    assert (got[1, 20].label, got[1, 20].probs) == ("P", {"P": 1.0, "C": 0.0})
    assert (0, 5) not in got  # an I frame: the map names neither I+ nor I-, nor L
    r = research.post("/api/projects/incpe/suggester/difficulty", json=_body(toy_labels()))
    assert r.status_code == 422 and "the difficulty labels are L and H" in r.json()["detail"]
    r = research.post("/api/projects/incpe/suggester/difficulty", json=_body(toy_labels(), map={"C+": "X"}))
    assert r.status_code == 422 and "not one of the project's letters" in r.json()["detail"]
    r = research.post("/api/projects/incpe/suggester/difficulty", json=_body(toy_labels(), map={"I+": "P"}))
    assert r.status_code == 422 and "names none of the 18 matched rows" in r.json()["detail"]
    assert len(_by_step(db, "incpe")) == 6  # the refusals kept the first import


def _run_jobs(db: Database, settings: Settings) -> list[str]:
    with db.read() as session:
        ids = list(session.exec(select(Job.id).where(Job.status == "queued").order_by(Job.id)).all())
    return [execute_job(db, settings, job_id, "test-worker") for job_id in ids]


def test_an_artifact_and_the_difficulty_labels_replace_each_other(app, db, settings, tokens, toy_store) -> None:  # type: ignore[no-untyped-def]
    _project(db, settings, toy_store, "ince", "INCE")
    artifact = import_artifact(db, settings, PUSHT_CNN, name="pusht cnn")["id"]
    research = client_for(app, tokens["researcher"])
    assert research.put("/api/projects/ince/suggester", json={"artifact": artifact}).status_code == 200
    assert _run_jobs(db, settings) == ["succeeded"]
    assert {s.source for s in _by_step(db, "ince").values()} == {"artifact"}

    body = _body(toy_labels(), map={"C+": "C"})
    state = research.post("/api/projects/ince/suggester/difficulty", json=body).json()["suggester"]
    assert state["source"] == "difficulty" and state["artifact"] is None and state["suggestions"] == 6
    assert {s.source for s in _by_step(db, "ince").values()} == {"difficulty"}  # the artifact's rows went
    r = research.post("/api/projects/ince/suggester/refresh")
    assert r.status_code == 422 and "difficulty labels" in r.json()["detail"]

    # attaching the artifact again: the difficulty rows go; a suggest job of the artifact that lost its place to
    # the difficulty labels meanwhile writes nothing
    state = research.put("/api/projects/ince/suggester", json={"artifact": artifact}).json()
    assert state["source"] == "artifact" and state["difficulty"] is None and state["suggestions"] == 0
    research.post("/api/projects/ince/suggester/difficulty", json=body)
    assert _run_jobs(db, settings) == ["succeeded"]
    assert {s.source for s in _by_step(db, "ince").values()} == {"difficulty"}
    research.put("/api/projects/ince/suggester", json={"artifact": artifact})
    assert _run_jobs(db, settings) == ["succeeded"]
    assert {s.source for s in _by_step(db, "ince").values()} == {"artifact"} and len(_by_step(db, "ince")) == 18
    # saving the page's form with no artifact chosen keeps difficulty labels (it detaches only an artifact)
    research.post("/api/projects/ince/suggester/difficulty", json=body)
    assert research.put("/api/projects/ince/suggester", json={"artifact": None, "display": "hidden"}).json()[
        "source"] == "difficulty"
    assert len(_by_step(db, "ince")) == 6


def test_a_labels_file_of_another_env_or_without_matching_frames_is_refused(app, db, tokens, lh) -> None:  # type: ignore[no-untyped-def]
    research = client_for(app, tokens["researcher"])
    url = "/api/projects/lh/suggester/difficulty"
    r = research.post(url, json=_body(toy_labels(env="pusht")))
    assert r.status_code == 422 and "measured on env 'pusht'" in r.json()["detail"] and "toy" in r.json()["detail"]
    r = research.post(url, json=_body(toy_labels(store="other-store")))
    detail = r.json()["detail"]
    assert r.status_code == 422 and "no row matches a frame of project 'lh'" in detail
    assert "other-store/ep0000" in detail and "toy-store/ep0000" in detail and "dasip import" in detail
    odd = toy_labels()
    odd["rows"] = [x for x in odd["rows"] if x["step"] % 5 == 2]
    r = research.post(url, json=_body(odd))
    assert r.status_code == 422 and "none of its steps is one of the project's frames" in r.json()["detail"]
    twice = toy_labels()
    twice["rows"].append(dict(twice["rows"][0]))
    r = research.post(url, json=_body(twice))
    assert r.status_code == 422 and "toy-store/ep0000 step 0 appears twice" in r.json()["detail"]
    for bad in [{"format": "other"}, {"format_version": 2}, {"rows": []}, {"display": "sometimes"}]:
        r = research.post(url, json={**_body(toy_labels()), **bad})
        assert r.status_code == 422, (bad, r.text)
    wrong_label = _body(toy_labels())
    wrong_label["rows"][0]["label"] = "X"
    assert research.post(url, json=wrong_label).status_code == 422
    annotator = client_for(app, tokens["a1"])
    r = annotator.post(url, json=_body(toy_labels()))
    assert r.status_code == 403 and "researcher" in r.json()["detail"]
    assert annotator.delete(url).status_code == 403
    assert research.post("/api/projects/nope/suggester/difficulty", json=_body(toy_labels())).status_code == 404
    with db.read() as session:  # nothing was stored by the refused requests
        assert session.get(Suggester, projects.get_project(session, "lh").id) is None
        assert session.exec(select(func.count()).select_from(Suggestion)).one() == 0
