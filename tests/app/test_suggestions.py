"""Machine suggestions and active learning: attaching a suggester (researchers only, matching labels), the suggest
job, the display rule (before / after the vote / hidden), suggestions never counted as votes, the uncertainty queue
orders, agreement against the suggester, and the retrain-every-N state machine through real train-cnn jobs."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlmodel import func, select

from app.core.config import Settings
from app.core.db import Database
from app.jobs import active_learning
from app.jobs.executor import execute_job
from app.models import Consensus, Frame, Job, Suggester, Suggestion, Vote
from app.services import projects, snapshots, suggestions, votes
from app.services.artifacts import import_artifact
from app.services.imports import import_path
from tests.support.app import client_for

ROOT = Path(__file__).resolve().parents[2]
PUSHT_CNN = ROOT / "checkpoints" / "pusht_cnn"  # classes I N C E
LETTERS = [{"letter": x} for x in "INCE"]


@pytest.fixture
def ince(db: Database, settings: Settings, toy_store: Path) -> str:
    """Project "ince" labelled I N C E (the committed Push-T CNN's classes), k=3, the toy store's 18 frames."""
    projects.create_project(db, "ince", labels=LETTERS, k=3)
    import_path(db, settings, "ince", toy_store, every=5, adaptive=False)
    return "ince"


@pytest.fixture
def artifact(db: Database, settings: Settings) -> str:
    return import_artifact(db, settings, PUSHT_CNN, name="pusht cnn")["id"]


def _frames(db: Database, project: str) -> list[int]:
    with db.read() as session:
        p = projects.get_project(session, project)
        return list(session.exec(select(Frame.id).where(Frame.project_id == p.id).order_by(Frame.seq)).all())


def _run_jobs(db: Database, settings: Settings) -> list[str]:
    """Run every queued job here, in submission order (what a worker would do)."""
    done = []
    with db.read() as session:
        ids = list(session.exec(select(Job.id).where(Job.status == "queued").order_by(Job.id)).all())
    for job_id in ids:
        done.append(execute_job(db, settings, job_id, "test-worker"))
    return done


def _attach(app, tokens, artifact: str, **extra) -> dict:  # type: ignore[no-untyped-def]
    r = client_for(app, tokens["researcher"]).put("/api/projects/ince/suggester", json={"artifact": artifact, **extra})
    assert r.status_code == 200, r.text
    return r.json()


def test_attach_computes_suggestions_shown_after_the_vote_by_default(app, db, settings, tokens, ince, artifact) -> None:  # type: ignore[no-untyped-def]
    state = _attach(app, tokens, artifact)
    assert state["artifact"]["id"] == artifact and state["display"] == "after"
    assert state["suggest_job"]["status"] == "queued"
    assert _run_jobs(db, settings) == ["succeeded"]
    res = client_for(app, tokens["researcher"]).get("/api/projects/ince/suggestions").json()
    frames = _frames(db, "ince")
    assert sorted(s["frame_id"] for s in res["suggestions"]) == sorted(frames)
    assert all(s["label"] in "INCE" and 0.25 <= s["confidence"] <= 1 and s["machine"] for s in res["suggestions"])
    uncertainty = [s["uncertainty"] for s in res["suggestions"]]
    assert uncertainty == sorted(uncertainty, reverse=True)  # most uncertain first

    a1 = client_for(app, tokens["a1"])
    nxt = a1.get("/api/projects/ince/next").json()
    assert nxt["suggestion"] is None and nxt["suggestion_after_vote"] is True  # not before the vote
    assert a1.get(f"/api/frames/{nxt['id']}/suggestion").json()["suggestion"] is None
    voted = a1.put(f"/api/frames/{nxt['id']}/vote?next=1", json={"label": "I"}).json()
    after = a1.get(f"/api/frames/{nxt['id']}/suggestion").json()
    assert after["my_vote"] == "I" and after["suggestion"]["label"] in "INCE" and after["suggestion"]["machine"]
    assert a1.get(f"/api/frames/{nxt['id']}").json()["suggestion"] == after["suggestion"]  # revisiting shows it
    assert voted["next"]["suggestion"] is None

    _attach(app, tokens, artifact, display="before")
    shown = a1.get("/api/projects/ince/next").json()
    assert shown["suggestion"]["label"] in "INCE" and shown["suggestion"]["display"] == "before"
    _attach(app, tokens, artifact, display="hidden")
    hidden = a1.get("/api/projects/ince/next").json()
    assert hidden["suggestion"] is None and hidden["suggestion_after_vote"] is False
    assert a1.get(f"/api/frames/{nxt['id']}/suggestion").json()["suggestion"] is None

    # detaching removes the suggestions
    _attach(app, tokens, None)
    with db.read() as session:
        assert session.exec(select(func.count()).select_from(Suggestion)).one() == 0


def test_a_suggestion_is_never_a_vote(app, db, settings, tokens, ince, artifact) -> None:  # type: ignore[no-untyped-def]
    _attach(app, tokens, artifact, display="before")
    _run_jobs(db, settings)
    with db.read() as session:
        assert session.exec(select(func.count()).select_from(Vote)).one() == 0
        assert session.exec(select(func.sum(Frame.n_votes))).one() == 0
        assert session.exec(select(func.count()).select_from(Consensus).where(Consensus.status != "open")).one() == 0
        sugg = {s.frame_id: s.label for s in session.exec(select(Suggestion)).all()}
    frame = _frames(db, "ince")[0]
    ids = [u.id for u in _users(db, "a1", "a2", "a3")]
    # two votes that agree with the machine: with k = 3 the frame stays open (the machine is no third vote)
    for uid in ids[:2]:
        votes.cast_vote(db, uid, frame, sugg[frame])
    with db.read() as session:
        row = session.get(Consensus, frame)
        assert row.status == "open" and row.n_votes == 2 and session.get(Frame, frame).n_votes == 2
    votes.cast_vote(db, ids[2], frame, "E" if sugg[frame] != "E" else "I")
    with db.read() as session:
        assert session.get(Consensus, frame).counts == {sugg[frame]: 2, ("E" if sugg[frame] != "E" else "I"): 1}
    snap = snapshots.load_snapshot(snapshots.create_snapshot("ince", db).id, db, settings)
    assert [(r.frame_id, r.n_votes, r.soft[sugg[frame]]) for r in snap.rows] == [(frame, 3, pytest.approx(2 / 3))]

    report = client_for(app, tokens["researcher"]).get("/api/projects/ince/agreement").json()["suggester"]
    assert report["frames_with_suggestion"] == 18 and report["display"] == "before"
    assert report["vs_consensus"] == 1.0 and report["vs_consensus_frames"] == 1
    by_user = {a["user"]: a for a in report["annotators"]}
    assert by_user["a1"] == {"user": "a1", "votes": 1, "agreement": 1.0} and by_user["a3"]["agreement"] == 0.0
    assert report["vs_oracle"] is not None


def _users(db: Database, *names: str):  # type: ignore[no-untyped-def]
    from app.models import User

    with db.read() as session:
        found = {u.name: u for u in session.exec(select(User).where(User.name.in_(names))).all()}
    return [found[n] for n in names]


def test_bad_suggester_input_is_refused(app, db, settings, tokens, ince, artifact, toy_store) -> None:  # type: ignore[no-untyped-def]
    research = client_for(app, tokens["researcher"])
    annotator = client_for(app, tokens["a1"])
    r = annotator.put("/api/projects/ince/suggester", json={"artifact": artifact})
    assert r.status_code == 403 and "researcher" in r.json()["detail"]
    assert annotator.get("/api/projects/ince/suggester").status_code == 403
    assert annotator.get("/api/projects/ince/suggestions").status_code == 403
    assert annotator.post("/api/projects/ince/suggester/retrain").status_code == 403
    # the default project labels I N G S C E: the artifact's I N C E do not match
    projects.create_project(db, "six", k=3)
    import_path(db, settings, "six", toy_store, every=5, adaptive=False)
    r = research.put("/api/projects/six/suggester", json={"artifact": artifact})
    assert r.status_code == 422 and "exactly the project's labels" in r.json()["detail"]
    for body, word in [({"artifact": "art-0000000000000000"}, "no artifact"), ({"artifact": "../etc"}, "not an artifact id"),
                       ({"display": "sometimes"}, "display"), ({"queue_order": "random"}, "queue_order"),
                       ({"retrain_every": 0}, "retrain_every"), ({"retrain_epochs": 5000}, "retrain_epochs")]:
        r = research.put("/api/projects/ince/suggester", json=body)
        assert r.status_code == 422 and word in r.text, (body, r.text)
    r = research.post("/api/projects/ince/suggester/refresh")
    assert r.status_code == 422 and "no suggester" in r.json()["detail"]
    assert research.put("/api/projects/nope/suggester", json={}).status_code == 404
    assert research.get("/api/frames/999999/suggestion").status_code == 404
    with db.read() as session:  # nothing was stored by the refused requests
        assert session.get(Suggester, projects.get_project(session, "six").id) is None
        assert session.exec(select(func.count()).select_from(Job)).one() == 0


def _seed_suggestions(db: Database, project: str, values: dict[int, tuple[float, float]]) -> None:
    """Suggestions with chosen (confidence, margin) per frame, written as the suggest job writes them."""
    with db.write() as session:
        p = projects.get_project(session, project)
        for fid, (conf, margin) in values.items():
            session.add(Suggestion(frame_id=fid, source="artifact", project_id=p.id, label="I", confidence=conf,
                                   margin=margin, uncertainty=round(1 - conf, 6), probs={}))


def test_uncertainty_and_margin_orders_serve_the_least_certain_frame_first(app, db, settings, tokens, ince) -> None:  # type: ignore[no-untyped-def]
    frames = _frames(db, "ince")
    # frames[5] is the least confident, frames[9] has the smallest margin; frames[0..2] have no suggestion
    conf = {fid: (0.9, 0.8) for fid in frames[3:]}
    conf[frames[5]] = (0.4, 0.3)
    conf[frames[9]] = (0.5, 0.01)
    conf[frames[12]] = (0.6, 0.5)
    _seed_suggestions(db, "ince", conf)
    a1, a2, a3 = (client_for(app, tokens[n]) for n in ("a1", "a2", "a3"))
    assert a1.get("/api/projects/ince/next").json()["id"] == frames[0]  # breadth-first by default
    a1.post(f"/api/frames/{frames[0]}/skip")  # gives up its lease on it

    research = client_for(app, tokens["researcher"])
    assert research.put("/api/projects/ince/suggester", json={"queue_order": "uncertainty"}).status_code == 200
    got = [c.get("/api/projects/ince/next").json()["id"] for c in (a1, a2, a3)]
    assert got == [frames[5]] * 3  # all three annotators on the most uncertain frame: its consensus comes first
    for c in (a1, a2, a3):
        c.put(f"/api/frames/{frames[5]}/vote", json={"label": "N"})
    assert a1.get("/api/projects/ince/next").json()["id"] == frames[9]

    research.put("/api/projects/ince/suggester", json={"queue_order": "margin"})
    with db.read() as session:
        assert session.get(Suggestion, (frames[9], "artifact")).uncertainty == pytest.approx(0.99)
    assert a2.get("/api/projects/ince/next").json()["id"] == frames[9]
    a2.put(f"/api/frames/{frames[9]}/vote", json={"label": "N"})
    a1.put(f"/api/frames/{frames[9]}/vote", json={"label": "N"})
    assert a1.get("/api/projects/ince/next").json()["id"] == frames[12]  # margin 0.5 next

    # once every scored frame is done, the unscored ones follow breadth-first
    with db.write() as session:
        for s in session.exec(select(Suggestion)).all():
            session.delete(s)
    _seed_suggestions(db, "ince", {frames[4]: (0.3, 0.1)})
    a3.put(f"/api/frames/{frames[9]}/vote", json={"label": "N"})
    assert a3.get("/api/projects/ince/next").json()["id"] == frames[4]
    a3.put(f"/api/frames/{frames[4]}/vote", json={"label": "N"})
    assert a3.get("/api/projects/ince/next").json()["id"] == frames[0]

    research.put("/api/projects/ince/suggester", json={"queue_order": "breadth-first"})
    assert a2.get("/api/projects/ince/next").json()["id"] == frames[0]  # fewest votes, then episode order


def test_retrain_every_n_consensus_labels_trains_attaches_and_refreshes(app, db, settings, tokens, ince) -> None:  # type: ignore[no-untyped-def]
    research = client_for(app, tokens["researcher"])
    r = research.put("/api/projects/ince/suggester", json={"retrain_every": 4, "retrain_epochs": 2,
                                                            "queue_order": "uncertainty"})
    assert r.status_code == 200 and r.json()["new_since_retrain"] == 0
    assert active_learning.tick(db, settings) == []  # nothing labelled yet
    frames = _frames(db, "ince")
    ids = [u.id for u in _users(db, "a1", "a2", "a3")]
    with db.read() as session:
        phase = dict(session.exec(select(Frame.id, Frame.phase).where(Frame.id.in_(frames))).all())
    for fid in frames[:5]:
        for uid in ids:
            votes.cast_vote(db, uid, fid, phase[fid])
    with db.read() as session:  # two callers that saw the same due count: one claims the retrain
        due = suggestions.retrain_due(session, projects.get_project(session, "ince"))
    assert due == 5
    notes = active_learning.tick(db, settings)
    assert len(notes) == 1 and "retrain job" in notes[0]
    with db.read() as session:
        project_id = projects.get_project(session, "ince").id
    assert suggestions.claim_retrain(db, project_id, due) is False  # claimed already (the job is running)
    assert active_learning.tick(db, settings) == []  # the train-cnn job has not run yet
    assert research.post("/api/projects/ince/suggester/retrain").status_code == 409  # one at a time
    assert _run_jobs(db, settings) == ["succeeded"]  # train-cnn
    notes = active_learning.tick(db, settings)
    assert len(notes) == 1 and "attached" in notes[0]
    assert _run_jobs(db, settings) == ["succeeded"]  # suggest
    state = research.get("/api/projects/ince/suggester").json()
    with db.read() as session:
        kinds = [j.kind for j in session.exec(select(Job).order_by(Job.id)).all()]
        rows = session.exec(select(Suggestion)).all()
    assert kinds == ["train-cnn", "suggest"]
    assert state["artifact"] is not None and state["suggestions"] == 18 and state["new_since_retrain"] == 0
    assert {r.artifact_id for r in rows} == {state["artifact"]["id"]}
    assert active_learning.tick(db, settings) == []  # not due again until 4 more labels
    # the queue now serves the frame the new CNN is least sure of among the open ones
    open_rows = sorted((r for r in rows if r.frame_id not in frames[:5]), key=lambda r: (-r.uncertainty, r.frame_id))
    nxt = client_for(app, tokens["a1"]).get("/api/projects/ince/next").json()["id"]
    assert nxt in {r.frame_id for r in open_rows if r.uncertainty == open_rows[0].uncertainty}


def _seed_disagreement(db: Database, project: str, values: dict[int, float | None]) -> None:
    """Suggestions with a chosen committee disagreement per frame (confidence 0.9 everywhere)."""
    with db.write() as session:
        p = projects.get_project(session, project)
        for fid, d in values.items():
            session.add(Suggestion(frame_id=fid, source="artifact", project_id=p.id, label="I", confidence=0.9,
                                   margin=0.8, uncertainty=0.1, disagreement=d, probs={}))


def test_disagreement_order_needs_a_committee_and_serves_the_most_disputed_frame_first(app, db, tokens, ince) -> None:  # type: ignore[no-untyped-def]
    frames = _frames(db, "ince")
    # frames[7] is the most disputed, then frames[3]; frames[10] has a suggestion but no committee's disagreement
    values: dict[int, float | None] = {fid: 0.01 for fid in frames[2:]}
    values.update({frames[7]: 0.6, frames[3]: 0.3, frames[10]: None})
    _seed_disagreement(db, "ince", values)
    research = client_for(app, tokens["researcher"])
    r = research.put("/api/projects/ince/suggester", json={"queue_order": "disagreement"})
    assert r.status_code == 422 and "committee" in r.json()["detail"] and r.json()["detail"].startswith("queue_order")
    for body in ({"committee": 0}, {"committee": 6}, {"committee": "three"}):
        r = research.put("/api/projects/ince/suggester", json=body)
        assert r.status_code == 422 and "committee" in r.text, (body, r.text)
    with db.read() as session:
        assert session.get(Suggester, projects.get_project(session, "ince").id) is None  # nothing stored

    r = research.put("/api/projects/ince/suggester", json={"queue_order": "disagreement", "committee": 3})
    assert r.status_code == 200, r.text
    state = r.json()
    assert state["queue_order"] == "disagreement" and state["committee"] == 3
    assert state["suggestions"] == len(frames) - 2 and state["with_disagreement"] == len(frames) - 3
    r = research.put("/api/projects/ince/suggester", json={"committee": 1})  # would leave the order without one
    assert r.status_code == 422 and r.json()["detail"].startswith("committee")

    a1, a2, a3 = (client_for(app, tokens[n]) for n in ("a1", "a2", "a3"))
    assert [c.get("/api/projects/ince/next").json()["id"] for c in (a1, a2, a3)] == [frames[7]] * 3
    for c in (a1, a2, a3):
        c.put(f"/api/frames/{frames[7]}/vote", json={"label": "N"})
    assert a1.get("/api/projects/ince/next").json()["id"] == frames[3]
    listed = research.get("/api/projects/ince/suggestions?order=disagreement").json()["suggestions"]
    assert [s["frame_id"] for s in listed[:2]] == [frames[7], frames[3]] and listed[0]["disagreement"] == 0.6
    assert listed[-1]["frame_id"] == frames[10] and listed[-1]["disagreement"] is None  # none: last

    # every disputed frame done: the frame without a disagreement and those without a suggestion, breadth-first
    with db.write() as session:
        for s in session.exec(select(Suggestion).where(Suggestion.frame_id != frames[10])).all():
            session.delete(s)
    a1.put(f"/api/frames/{frames[3]}/vote", json={"label": "N"})
    assert a1.get("/api/projects/ince/next").json()["id"] == frames[0]


def test_a_retrain_with_a_committee_stores_each_frames_disagreement(app, db, settings, tokens, ince) -> None:  # type: ignore[no-untyped-def]
    research = client_for(app, tokens["researcher"])
    r = research.put("/api/projects/ince/suggester", json={"retrain_epochs": 2, "committee": 2,
                                                            "queue_order": "disagreement"})
    assert r.status_code == 200, r.text
    frames = _frames(db, "ince")
    ids = [u.id for u in _users(db, "a1", "a2", "a3")]
    with db.read() as session:
        phase = dict(session.exec(select(Frame.id, Frame.phase).where(Frame.id.in_(frames))).all())
    for fid in frames[:6]:
        for uid in ids:
            votes.cast_vote(db, uid, fid, phase[fid])
    assert research.post("/api/projects/ince/suggester/retrain").status_code == 202
    with db.read() as session:
        job = session.exec(select(Job)).one()
    assert job.params["committee"] == 2
    assert _run_jobs(db, settings) == ["succeeded"]  # train-cnn: the CNN and one more committee member
    assert len(active_learning.tick(db, settings)) == 1
    assert _run_jobs(db, settings) == ["succeeded"]  # suggest, with the committee
    state = research.get("/api/projects/ince/suggester").json()
    assert state["artifact"]["committee"] == 2 and state["with_disagreement"] == state["suggestions"] == 18
    with db.read() as session:
        rows = session.exec(select(Suggestion)).all()
    assert all(r.disagreement is not None and r.disagreement >= 0 for r in rows)
    assert len({r.disagreement for r in rows}) > 1  # graded, not one value for every frame
    top = max((r for r in rows if r.frame_id not in frames[:6]), key=lambda r: r.disagreement)
    assert client_for(app, tokens["a1"]).get("/api/projects/ince/next").json()["id"] == top.frame_id
