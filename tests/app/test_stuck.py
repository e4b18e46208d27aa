"""Stuck frames (open frames that can no longer get k distinct votes): detected, shown, and resolved by
reassigning, by lowering the frame's own k with a reason, or by adjudication; exports say what they leave out."""

from __future__ import annotations

import threading

from sqlmodel import select

from app.models import FrameSlot, Lease, Vote
from app.services import votes
from app.services.errors import Conflict
from app.services.users import user_for_token
from tests.support.app import client_for


def _two_votes_and_a_skip(clients, frame_id: int, skipper: str = "a3") -> None:  # type: ignore[no-untyped-def]
    for name, c in clients.items():
        if name == skipper:
            assert c.post(f"/api/frames/{frame_id}/skip").status_code == 200
        else:
            assert c.put(f"/api/frames/{frame_id}/vote", json={"label": "I"}).status_code == 200


def _clients(app, tokens):  # type: ignore[no-untyped-def]
    return {n: client_for(app, tokens[n]) for n in ("a1", "a2", "a3")}


def test_a_skipped_frame_is_stuck_shown_and_reassigned(app, db, toy_project, tokens) -> None:
    """k = 3 and three annotators: the frame one of them skipped can never get its third vote."""
    cs = _clients(app, tokens)
    res = client_for(app, tokens["researcher"])
    _two_votes_and_a_skip(cs, 1)
    for c in cs.values():  # another frame resolves, so there is something to export
        c.put("/api/frames/2/vote", json={"label": "N"})

    assert cs["a1"].get("/api/projects/toy").json()["counts"]["stuck"] == 1  # everyone sees the count
    stuck = res.get("/api/projects/toy/stuck").json()
    assert stuck["annotators"] == 3 and stuck["total"] == 1
    (item,) = stuck["frames"]
    assert (item["id"], item["n_votes"], item["k"], item["needed"], item["available"], item["skipped_by"]) == (
        1, 2, 3, 1, 0, ["a3"])
    assert "a3" in item["why"] and "nobody is left" in item["why"]
    review = res.get("/api/projects/toy/review").json()
    assert review["stuck"] == 1 and [(f["id"], f["reason"]) for f in review["frames"]] == [(1, "stuck")]
    assert cs["a1"].get("/api/projects/toy/stuck").status_code == 403

    r = res.get("/api/projects/toy/export?format=jsonl")
    assert r.status_code == 200 and len(r.text.splitlines()) == 1
    assert r.headers["x-dasip-left-out"] == "17"  # 16 frames still waiting for votes and the stuck one
    assert r.headers["x-dasip-left-out-why"] == "waiting=16; stuck=1; review=0"

    assert res.post("/api/frames/1/reassign", json={"user": "a1"}).status_code == 409  # a1 never skipped it
    assert res.post("/api/frames/1/reassign", json={"user": "nobody"}).status_code == 404
    r = res.post("/api/frames/1/reassign", json={"user": "a3"})
    assert r.status_code == 200 and r.json()["cleared_skips"] == ["a3"]
    assert res.get("/api/projects/toy/stuck").json()["total"] == 0
    assert cs["a3"].get("/api/projects/toy/progress").json()["skipped"] == 0
    detail = res.get("/api/frames/1").json()
    assert [(a["action"], a["user"], a["detail"]) for a in detail["actions"]] == [
        ("reassign", "res", {"cleared_skips": ["a3"]})]
    assert cs["a3"].put("/api/frames/1/vote", json={"label": "I"}).json()["consensus"]["status"] == "resolved"


def test_lowering_a_frames_k_moves_its_votes_into_the_remaining_slots(app, db, toy_project, tokens) -> None:
    cs = _clients(app, tokens)
    res = client_for(app, tokens["researcher"])
    # a1, a2, a3 lease slots 0, 1, 2 of frame 1; a2 skips (slot 1 freed); a1 and a3 vote: slots 0 and 2
    for name in ("a1", "a2", "a3"):
        assert cs[name].get("/api/projects/toy/next").json()["id"] == 1
    cs["a2"].post("/api/frames/1/skip")
    for name in ("a1", "a3"):
        cs[name].put("/api/frames/1/vote", json={"label": "C"})
    with db.read() as s:
        assert sorted(s.exec(select(Vote.slot).where(Vote.frame_id == 1)).all()) == [0, 2]

    bad = [({"k": 2, "reason": "  "}, 422), ({"k": 3, "reason": "x"}, 422), ({"k": 1, "reason": "x"}, 409),
           ({"k": 0, "reason": "x"}, 422), ({"k": 2}, 422)]
    for body, status in bad:
        r = res.put("/api/frames/1/k", json=body)
        assert r.status_code == status and isinstance(r.json()["detail"], str), (body, r.text)
    assert cs["a1"].put("/api/frames/1/k", json={"k": 2, "reason": "x"}).status_code == 403
    assert res.put("/api/frames/99999/k", json={"k": 2, "reason": "x"}).status_code == 404

    r = res.put("/api/frames/1/k", json={"k": 2, "reason": "a2 cannot see the disk in this frame"})
    assert r.status_code == 200, r.text
    assert r.json()["k"] == 2 and r.json()["consensus"]["status"] == "resolved"
    with db.read() as s:
        assert sorted(s.exec(select(Vote.slot).where(Vote.frame_id == 1)).all()) == [0, 1]
        assert sorted(s.exec(select(FrameSlot.slot).where(FrameSlot.frame_id == 1)).all()) == [0, 1]
    detail = res.get("/api/frames/1").json()
    assert detail["k"] == 2 and detail["actions"][-1]["detail"] == {
        "from": 3, "to": 2, "reason": "a2 cannot see the disk in this frame"}
    # the frame is complete for its own k: nobody gets it or can add a vote
    late = client_for(app, tokens["admin"])
    assert late.put("/api/frames/1/vote", json={"label": "C"}).status_code == 409
    assert cs["a2"].get("/api/projects/toy/next").json()["id"] != 1
    assert cs["a2"].get("/api/projects/toy/progress").json()["remaining"] == 17  # frame 1 is not open
    counts = res.get("/api/projects/toy").json()["counts"]
    assert (counts["votes_needed"], counts["resolved"], counts["stuck"]) == (18 * 3 - 1, 1, 0)
    project_id = 1
    assert votes.consensus_mismatches(db, project_id) == []
    # the project's k changing later leaves the frame's own k (below it) alone
    admin = client_for(app, tokens["admin"])
    assert admin.patch("/api/projects/toy", json={"k": 2}).status_code == 200
    with db.read() as s:
        assert sorted(s.exec(select(FrameSlot.slot).where(FrameSlot.frame_id == 1)).all()) == [0, 1]
        assert sorted(s.exec(select(FrameSlot.slot).where(FrameSlot.frame_id == 2)).all()) == [0, 1]
    assert votes.consensus_mismatches(db, project_id) == []


def test_adjudicating_a_stuck_frame_resolves_it(app, toy_project, tokens) -> None:
    cs = _clients(app, tokens)
    res = client_for(app, tokens["researcher"])
    _two_votes_and_a_skip(cs, 3)
    assert res.get("/api/projects/toy/stuck").json()["total"] == 1
    assert res.put("/api/frames/3/adjudication", json={"label": "I"}).json()["method"] == "adjudicated"
    assert res.get("/api/projects/toy/stuck").json()["total"] == 0
    assert res.put("/api/frames/3/k", json={"k": 2, "reason": "x"}).status_code == 409  # adjudicated already


def test_k_above_the_annotators_makes_every_open_frame_stuck(app, db, toy_project, tokens) -> None:
    admin = client_for(app, tokens["admin"])
    res = client_for(app, tokens["researcher"])
    uid = user_for_token(db, tokens["a3"]).id
    assert admin.patch(f"/api/users/{uid}", json={"is_active": False}).status_code == 200
    stuck = res.get("/api/projects/toy/stuck?limit=2").json()
    assert stuck["annotators"] == 2 and stuck["total"] == 18 and len(stuck["frames"]) == 2


def test_lowering_k_races_a_vote_and_exactly_k_holds(db, toy_project, tokens) -> None:
    """A lowered k and a vote on the same frame at the same moment: whichever comes second sees the first."""
    ids = {n: user_for_token(db, tokens[n]).id for n in ("a1", "a2", "a3")}
    researcher = user_for_token(db, tokens["researcher"]).id
    outcomes: dict[str, str] = {}
    for frame_id in (4, 5, 6):
        votes.cast_vote(db, ids["a1"], frame_id, "N")
        votes.cast_vote(db, ids["a2"], frame_id, "N")
        votes.skip_frame(db, ids["a3"], frame_id)
        start = threading.Barrier(2)

        def lower(fid: int = frame_id, start: threading.Barrier = start) -> None:
            start.wait()
            try:
                from app.services.stuck import lower_k
                lower_k(db, researcher, fid, 2, "race")
                outcomes[f"k{fid}"] = "ok"
            except Conflict:
                outcomes[f"k{fid}"] = "409"

        def vote(fid: int = frame_id, start: threading.Barrier = start) -> None:
            start.wait()
            try:
                votes.cast_vote(db, ids["a3"], fid, "N")  # a revisit by id is allowed after a skip
                outcomes[f"v{fid}"] = "ok"
            except Conflict:
                outcomes[f"v{fid}"] = "409"

        threads = [threading.Thread(target=lower), threading.Thread(target=vote)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert sorted([outcomes[f"k{frame_id}"], outcomes[f"v{frame_id}"]]) == ["409", "ok"], outcomes
    with db.read() as s:
        for frame_id in (4, 5, 6):
            slots = sorted(s.exec(select(FrameSlot.slot).where(FrameSlot.frame_id == frame_id)).all())
            used = sorted(s.exec(select(Vote.slot).where(Vote.frame_id == frame_id)).all())
            assert used == slots  # every slot of the frame's own k holds exactly one vote
            assert s.exec(select(Lease).where(Lease.frame_id == frame_id)).all() == []
    assert votes.consensus_mismatches(db, 1) == []
