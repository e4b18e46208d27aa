"""Quality control: gold frames hidden among the queue with per-annotator accuracy, reviewers' accept / reject
with a comment the annotators see, undo of an adjudication, the spot-check sample, each annotator's own
agreement."""

from __future__ import annotations

from app.models import UNSURE
from app.services import votes
from tests.support.app import client_for


def _vote(app, tokens, frame_id: int, labels: list[str]) -> None:  # type: ignore[no-untyped-def]
    for name, label in zip(("a1", "a2", "a3"), labels, strict=True):
        r = client_for(app, tokens[name]).put(f"/api/frames/{frame_id}/vote", json={"label": label})
        assert r.status_code == 200, r.text


def test_gold_frames_are_hidden_and_measure_each_annotator(app, db, toy_project, tokens) -> None:
    res = client_for(app, tokens["researcher"])
    a1, a2 = client_for(app, tokens["a1"]), client_for(app, tokens["a2"])
    assert a1.put("/api/frames/1/gold", json={"label": "I"}).status_code == 403
    assert res.put("/api/frames/1/gold", json={"label": UNSURE}).status_code == 422
    assert res.put("/api/frames/1/gold", json={"label": "Q"}).status_code == 422
    assert res.put("/api/frames/1/gold", json={"label": "i"}).json() == {"frame_id": 1, "gold": "I"}
    assert res.put("/api/frames/99999/gold", json={"label": "I"}).status_code == 404
    first = a1.get("/api/projects/toy/next").json()
    assert first["id"] == 1 and "gold" not in first  # in the queue like any frame, and not marked
    assert "gold" not in a1.get("/api/frames/1").json()
    assert res.get("/api/frames/1").json()["gold"] == "I"
    _vote(app, tokens, 1, ["I", "N", "I"])

    report = res.get("/api/projects/toy/gold").json()
    assert [(f["frame_id"], f["label"], f["votes"], f["correct"]) for f in report["frames"]] == [(1, "I", 3, 2)]
    assert {a["user"]: a["accuracy"] for a in report["annotators"]} == {"a1": 1.0, "a2": 0.0, "a3": 1.0}
    mine = a2.get("/api/projects/toy/my-quality").json()
    assert mine["gold"] == {"votes": 1, "correct": 0, "accuracy": 0.0}
    assert mine["agreement_with_consensus"] == 0.0 and mine["resolved_voted"] == 1
    rows = {a["user"]: a for a in res.get("/api/projects/toy/agreement").json()["annotators"]}
    assert (rows["a2"]["gold_votes"], rows["a2"]["gold_accuracy"], rows["a1"]["gold_accuracy"]) == (1, 0.0, 1.0)
    assert res.delete("/api/frames/1/gold").json()["gold"] is None
    assert res.delete("/api/frames/1/gold").status_code == 404
    assert res.get("/api/projects/toy/gold").json() == {"frames": [], "annotators": []}


def test_reviewers_accept_or_reject_with_a_comment_the_annotators_see(app, db, toy_project, tokens) -> None:
    res = client_for(app, tokens["researcher"])
    _vote(app, tokens, 2, ["N", "N", "I"])
    _vote(app, tokens, 4, ["C", "C", "C"])
    assert res.post("/api/frames/3/review", json={"decision": "accept"}).status_code == 409  # no votes yet
    r = res.post("/api/frames/2/review", json={"decision": "reject"})
    assert r.status_code == 422 and "comment" in r.json()["detail"]
    assert res.post("/api/frames/2/review", json={"decision": "maybe", "comment": "x"}).status_code == 422
    assert client_for(app, tokens["a1"]).post("/api/frames/2/review", json={"decision": "accept"}).status_code == 403

    r = res.post("/api/frames/2/review", json={"decision": "reject", "comment": "The disk touches the T here: C."})
    assert r.status_code == 200 and r.json()["consensus"]["status"] == "review"
    review = res.get("/api/projects/toy/review").json()
    assert [(f["id"], f["reason"]) for f in review["frames"]] == [(2, "rejected")]
    assert res.post("/api/frames/4/review", json={"decision": "accept", "comment": "right"}).json()["decision"] == "accepted"
    mine = client_for(app, tokens["a3"]).get("/api/projects/toy/my-quality").json()
    assert mine["reviews"] == {"accepted": 1, "rejected": 1}
    rejected = next(f for f in mine["feedback"] if f["decision"] == "rejected")
    assert (rejected["frame_id"], rejected["comment"], rejected["my_label"], rejected["reviewer"]) == (
        2, "The disk touches the T here: C.", "I", "res")
    # a vote changed meanwhile keeps the frame in review: the rejection stands until a researcher decides
    client_for(app, tokens["a3"]).put("/api/frames/2/vote", json={"label": "N"})
    assert res.get("/api/frames/2").json()["consensus"]["status"] == "review"
    assert res.put("/api/frames/2/adjudication", json={"label": "C"}).json()["method"] == "adjudicated"
    assert res.post("/api/frames/2/review", json={"decision": "reject", "comment": "x"}).status_code == 409
    assert res.delete("/api/frames/2/review").json()["decision"] is None
    assert res.delete("/api/frames/2/review").status_code == 404
    assert res.get("/api/frames/2").json()["review"] is None
    # the spot-check sample: agreed frames nobody reviewed (frame 4 was, frame 2 is adjudicated)
    _vote(app, tokens, 5, ["E", "E", "N"])
    assert [f["id"] for f in res.get("/api/projects/toy/spot-check?n=5").json()] == [5]
    assert votes.consensus_mismatches(db, 1) == []


def test_undo_of_an_adjudication_puts_back_what_it_replaced(app, db, toy_project, tokens) -> None:
    res = client_for(app, tokens["researcher"])
    _vote(app, tokens, 6, ["I", "N", UNSURE])  # a tie: review
    assert res.post("/api/frames/6/adjudication/undo").status_code == 409  # nothing to undo
    res.put("/api/frames/6/adjudication", json={"label": "I"})
    res.put("/api/frames/6/adjudication", json={"label": "N"})
    assert [a["frame_id"] for a in res.get("/api/projects/toy/adjudications").json()] == [6]
    r = res.post("/api/frames/6/adjudication/undo")
    assert r.status_code == 200 and (r.json()["label"], r.json()["method"]) == ("I", "adjudicated")
    r = res.post("/api/frames/6/adjudication/undo").json()
    assert (r["status"], r["label"]) == ("review", None)  # back to the votes' own result
    assert res.post("/api/frames/6/adjudication/undo").status_code == 409
    assert res.get("/api/projects/toy/adjudications").json() == []
    actions = [a["action"] for a in res.get("/api/frames/6").json()["actions"]]
    assert actions == ["adjudicate", "adjudicate", "undo_adjudication", "undo_adjudication"]
    assert client_for(app, tokens["a1"]).post("/api/frames/6/adjudication/undo").status_code == 403
    assert votes.consensus_mismatches(db, 1) == []
