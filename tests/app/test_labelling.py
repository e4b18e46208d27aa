"""The queue, votes, skips, timeline mode, consensus and review through the API."""

from __future__ import annotations

from collections import Counter, defaultdict

import pytest
from sqlmodel import select

from app.models import UNSURE, Frame, Vote, VoteEvent
from app.services import queue, votes
from app.services.consensus import resolve, soft_labels
from tests.support.app import client_for, make_user


def _next(c, project: str = "toy"):  # type: ignore[no-untyped-def]
    r = c.get(f"/api/projects/{project}/next")
    assert r.status_code in (200, 204), r.text
    return r.json() if r.status_code == 200 else None


def test_queue_is_breadth_first_leased_and_exactly_k(app, db, toy_project, tokens) -> None:
    a1, a2, a3 = (client_for(app, tokens[n]) for n in ("a1", "a2", "a3"))
    a4 = client_for(app, make_user(db, "a4"))
    first = _next(a1)
    assert first["index"] == 0 and first["episode"]["position"] == 0
    assert first["image_url"] == f"/api/frames/{first['id']}/image"
    assert [n["index"] for n in first["neighbours"]] == [0, 5, 10, 15]
    assert "phase" not in first  # the oracle is never shown to annotators
    assert _next(a1)["id"] == first["id"]  # asking again returns the leased frame
    assert _next(a2)["id"] == first["id"]  # three slots: three annotators share the frame
    assert _next(a3)["id"] == first["id"]
    fourth = _next(a4)
    assert fourth["id"] != first["id"] and fourth["index"] == 5  # every slot of frame 0 is leased
    assert a1.put(f"/api/frames/{first['id']}/vote", json={"label": "I"}).status_code == 200
    # a1 voted frame 0; next is the frame with fewest votes in episode order that a1 has not seen.
    second = _next(a1)
    assert second["id"] == fourth["id"]
    # Everyone labels until the queue is empty.
    seen: dict[str, list[int]] = defaultdict(list)
    clients = {"a1": a1, "a2": a2, "a3": a3, "a4": a4}
    active = dict(clients)
    while active:
        for name, c in list(active.items()):
            f = _next(c)
            if f is None:
                del active[name]
                continue
            seen[name].append(f["id"])
            assert c.put(f"/api/frames/{f['id']}/vote", json={"label": "N"}).status_code == 200
    for name, ids in seen.items():
        assert len(ids) == len(set(ids)), f"{name} got a frame twice"
    with db.read() as s:
        rows = s.exec(select(Vote.frame_id, Vote.user_id, Vote.slot)).all()
        frames = s.exec(select(Frame)).all()
    per_frame = defaultdict(list)
    for fid, uid, slot in rows:
        per_frame[fid].append((uid, slot))
    assert len(frames) == 18
    for f in frames:
        voters = per_frame[f.id]
        assert len(voters) == 3 and len({u for u, _ in voters}) == 3 and sorted(s for _, s in voters) == [0, 1, 2]
        assert f.n_votes == 3
    assert votes.consensus_mismatches(db, frames[0].project_id) == []


def test_lease_expires_and_votes_beyond_k_are_refused(db, toy_project, tokens) -> None:
    ids = {}
    for name in ("a1", "a2", "a3"):
        from app.services.users import user_for_token

        ids[name] = user_for_token(db, tokens[name]).id
    for name in ("a1", "a2", "a3"):
        # A lease that is already over: as if the annotators walked away.
        f = queue.next_frame(db, ids[name], "toy", lease_s=-1)
        assert f["index"] == 0
    late = make_user(db, "late")
    from app.services.users import user_for_token

    late_id = user_for_token(db, late).id
    assert queue.next_frame(db, late_id, "toy")["index"] == 0  # expired leases do not hold the slots
    for name in ("a1", "a2"):
        votes.cast_vote(db, ids[name], 1, "I")
    votes.cast_vote(db, late_id, 1, "I")
    from app.services.errors import Conflict

    with pytest.raises(Conflict):
        votes.cast_vote(db, ids["a3"], 1, "I")  # k votes already


def test_vote_change_is_audited_and_undo(app, db, toy_project, tokens) -> None:
    a1 = client_for(app, tokens["a1"])
    res = client_for(app, tokens["researcher"])
    f = _next(a1)
    url = f"/api/frames/{f['id']}/vote"
    assert a1.put(url, json={"label": "i"}).json()["label"] == "I"  # letters in any case
    r = a1.put(url, json={"label": "N"}).json()
    assert r["changed"] and r["n_votes"] == 1
    assert a1.put(url, json={"label": "N"}).json()["changed"] is False
    detail = res.get(f"/api/frames/{f['id']}").json()
    assert [(h["old"], h["new"]) for h in detail["history"]] == [(None, "I"), ("I", "N")]
    assert detail["votes"][0]["user"] == "a1"
    mine = a1.get(f"/api/frames/{f['id']}").json()
    assert "votes" not in mine and "history" not in mine and "phase" not in mine  # names only for researchers
    assert mine["n_votes"] == 1 and mine["consensus"]["counts"] == {"N": 1} and mine["my_vote"] == "N"
    assert a1.delete(url).status_code == 200
    assert a1.delete(url).status_code == 404
    with db.read() as s:
        events = s.exec(select(VoteEvent).order_by(VoteEvent.id)).all()
        assert [(e.old_label, e.new_label) for e in events] == [(None, "I"), ("I", "N"), ("N", None)]
        assert s.exec(select(Vote)).all() == []


def test_errors_wrong_label_unknown_frame_full_frame(app, db, toy_project, tokens) -> None:
    a1 = client_for(app, tokens["a1"])
    f = _next(a1)
    r = a1.put(f"/api/frames/{f['id']}/vote", json={"label": "Q"})
    assert r.status_code == 422 and "Q" in r.json()["detail"]
    assert a1.put(f"/api/frames/{f['id']}/vote", json={}).status_code == 422
    r = a1.put("/api/frames/99999/vote", json={"label": "I"})
    assert r.status_code == 404 and r.json() == {"detail": "no frame with id 99999"}
    assert a1.get("/api/projects/nope/next").status_code == 404
    for name in ("a2", "a3", "researcher"):
        assert client_for(app, tokens[name]).put(f"/api/frames/{f['id']}/vote", json={"label": "I"}).status_code in (
            200,
            409,
        )
    r = client_for(app, make_user(db, "late")).put(f"/api/frames/{f['id']}/vote", json={"label": "I"})
    assert r.status_code == 409


def test_unsure_and_ties_go_to_review_then_adjudication(app, db, toy_project, tokens) -> None:
    cs = [client_for(app, tokens[n]) for n in ("a1", "a2", "a3")]
    res = client_for(app, tokens["researcher"])
    f1 = _next(cs[0])["id"]
    for c, label in zip(cs, ["I", "N", UNSURE], strict=True):  # a tie between I and N
        assert c.put(f"/api/frames/{f1}/vote", json={"label": label}).status_code == 200
    f2 = _next(cs[0])["id"]
    for c, label in zip(cs, ["I", UNSURE, UNSURE], strict=True):  # too many "unsure"
        c.put(f"/api/frames/{f2}/vote", json={"label": label})
    f3 = _next(cs[0])["id"]
    for c, label in zip(cs, ["N", "N", "I"], strict=True):
        c.put(f"/api/frames/{f3}/vote", json={"label": label})
    review = res.get("/api/projects/toy/review").json()
    assert review["total"] == 2
    assert {(x["id"], x["reason"]) for x in review["frames"]} == {(f1, "tie"), (f2, "unsure")}
    assert res.get(f"/api/frames/{f3}").json()["consensus"] | {"soft": None} == {
        "status": "resolved", "label": "N", "method": "majority", "counts": {"I": 1, "N": 2}, "unsure": 0,
        "soft": None,
    }
    assert cs[0].put(f"/api/frames/{f1}/adjudication", json={"label": "I"}).status_code == 403
    assert res.put(f"/api/frames/{f1}/adjudication", json={"label": UNSURE}).status_code == 422
    adj = res.put(f"/api/frames/{f1}/adjudication", json={"label": "N"}).json()
    assert adj["status"] == "resolved" and adj["method"] == "adjudicated" and adj["label"] == "N"
    assert res.get("/api/projects/toy/review").json()["total"] == 1
    assert res.delete(f"/api/frames/{f1}/adjudication").json()["status"] == "review"
    with db.read() as s:
        pid = s.exec(select(Frame.project_id)).first()
    assert votes.consensus_mismatches(db, pid) == []


def test_skip_is_remembered(app, toy_project, tokens) -> None:
    a1 = client_for(app, tokens["a1"])
    f = _next(a1)
    assert a1.post(f"/api/frames/{f['id']}/skip").status_code == 200
    following = _next(a1)
    assert following["id"] != f["id"]
    assert a1.get("/api/projects/toy/progress").json()["skipped"] == 1
    # The skipped frame still goes to others.
    assert _next(client_for(app, tokens["a2"]))["id"] == f["id"]
    # A revisit on purpose is allowed.
    assert a1.put(f"/api/frames/{f['id']}/vote", json={"label": "I"}).status_code == 200


def test_timeline_mode_votes_segments(app, db, toy_project, tokens) -> None:
    a1, a2 = client_for(app, tokens["a1"]), client_for(app, tokens["a2"])
    episodes = a1.get("/api/projects/toy/episodes").json()
    assert [e["frames"] for e in episodes] == [9, 9]
    ep = episodes[0]["id"]
    r = a1.put(f"/api/episodes/{ep}/timeline", json={"segments": [
        {"start": 0, "end": 9, "label": "I"}, {"start": 10, "end": 19, "label": "N"},
        {"start": 20, "end": 34, "label": "C"}, {"start": 35, "end": 39, "label": "E"}]})
    assert r.status_code == 200, r.text
    assert r.json() == {"voted": 9, "changed": 0, "unchanged": 0, "full": []}
    detail = a1.get(f"/api/episodes/{ep}").json()
    assert [f["my_vote"] for f in detail["frames"]] == ["I", "I", "N", "N", "C", "C", "C", "E", "E"]
    assert detail["next_id"] == episodes[1]["id"] and detail["previous_id"] is None
    # Moving a boundary changes the votes it covers (audited as changes).
    r = a1.put(f"/api/episodes/{ep}/timeline", json={"segments": [{"start": 5, "end": 14, "label": "N"}]})
    assert r.json() == {"voted": 0, "changed": 1, "unchanged": 1, "full": []}
    assert a1.put(f"/api/episodes/{ep}/timeline", json={"segments": [
        {"start": 0, "end": 10, "label": "I"}, {"start": 10, "end": 12, "label": "N"}]}).status_code == 422
    assert a1.put(f"/api/episodes/{ep}/timeline", json={"segments": [{"start": 0, "end": 3, "label": "X"}]}).status_code == 422
    # Frames without a free slot are reported, not voted.
    client_for(app, tokens["a3"]).put(f"/api/episodes/{ep}/timeline", json={"segments": [{"start": 0, "end": 39, "label": "I"}]})
    client_for(app, tokens["researcher"]).put(f"/api/episodes/{ep}/timeline", json={"segments": [{"start": 0, "end": 4, "label": "I"}]})
    r = a2.put(f"/api/episodes/{ep}/timeline", json={"segments": [{"start": 0, "end": 39, "label": "I"}]}).json()
    assert r["voted"] == 8 and len(r["full"]) == 1
    with db.read() as s:
        modes = Counter(s.exec(select(Vote.mode)).all())
    assert modes == {"timeline": 27}
    a = client_for(app, tokens["researcher"]).get("/api/projects/toy/agreement").json()
    assert a["votes_per_minute_by_mode"]["timeline"]["votes"] == 27


def test_progress_and_project(app, toy_project, tokens) -> None:
    a1 = client_for(app, tokens["a1"])
    for _ in range(4):
        f = _next(a1)
        a1.put(f"/api/frames/{f['id']}/vote", json={"label": "I"})
    p = a1.get("/api/projects/toy/progress").json()
    assert p == {"done_today": 4, "done": 4, "remaining": 14, "skipped": 0}
    proj = a1.get("/api/projects/toy").json()
    assert [x["letter"] for x in proj["labels"]] == list("INGSCE")
    assert proj["labels"][1]["name"] == "Near" and "10cm" in proj["labels"][1]["description"]
    assert proj["k"] == 3 and proj["counts"]["frames"] == 18 and proj["counts"]["votes"] == 4
    assert [x["name"] for x in a1.get("/api/projects").json()] == ["toy"]


def test_changing_k_adds_and_frees_slots(app, db, toy_project, tokens) -> None:
    admin = client_for(app, tokens["admin"])
    cs = [client_for(app, tokens[n]) for n in ("a1", "a2", "a3")]
    f = _next(cs[0])["id"]
    for c in cs:
        c.put(f"/api/frames/{f}/vote", json={"label": "I"})
    assert admin.patch("/api/projects/toy", json={"k": 2}).status_code == 409
    assert admin.patch("/api/projects/toy", json={"k": 4}).status_code == 422  # only three annotators
    make_user(db, "a4")
    assert admin.patch("/api/projects/toy", json={"k": 4}).json()["k"] == 4
    assert client_for(app, tokens["a1"]).get(f"/api/frames/{f}").json()["consensus"]["status"] == "open"
    r = client_for(app, tokens["researcher"]).put(f"/api/frames/{f}/vote", json={"label": "I"})
    assert r.status_code == 200 and r.json()["consensus"]["method"] == "unanimous"
    assert client_for(app, tokens["a1"]).patch("/api/projects/toy", json={"k": 5}).status_code == 403


def test_resolve_rules() -> None:
    assert resolve(["I", "I"], 3).status == "open"
    assert (resolve(["I", "I", "I"], 3).method, resolve(["I", "I", "I"], 3).label) == ("unanimous", "I")
    assert (resolve(["I", "N", "I"], 3).method, resolve(["I", "N", "I"], 3).label) == ("majority", "I")
    assert resolve(["I", "I", UNSURE], 3).label == "I"
    assert resolve(["I", "N", "G"], 3).status == "review"
    assert resolve(["I", UNSURE, UNSURE], 3).status == "review"
    assert resolve([UNSURE] * 3, 3).status == "review"
    assert resolve(["I", "N", "G"], 3, adjudicated="G").method == "adjudicated"
    assert resolve(["I", "I", "N", "N", "E"], 5).status == "review"
    assert soft_labels({"I": 2, "N": 1}, list("INE")) == {"I": 2 / 3, "N": 1 / 3, "E": 0.0}


def _my_leases(db, token: str) -> list[int]:  # type: ignore[no-untyped-def]
    from app.models import Lease
    from app.services.users import user_for_token

    uid = user_for_token(db, token).id
    with db.read() as s:
        return sorted(s.exec(select(Lease.frame_id).where(Lease.user_id == uid)).all())


def test_vote_with_next_is_one_round_trip_with_the_queue_rules(app, db, toy_project, tokens) -> None:
    a1, a2, a3 = (client_for(app, tokens[n]) for n in ("a1", "a2", "a3"))
    a4_token = make_user(db, "a4")
    a4 = client_for(app, a4_token)
    first = _next(a1)
    assert _next(a2)["id"] == first["id"] and _next(a3)["id"] == first["id"]
    held = _next(a4)  # frame 0's three slots are leased, so a4 holds the next frame
    r = a1.put(f"/api/frames/{first['id']}/vote?next=1", json={"label": "I"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["frame_id"], body["label"], body["n_votes"]) == (first["id"], "I", 1)
    following = body["next"]
    # The same frame GET /next would hand out (fewest votes, then episode order), leased to a1 already.
    assert following["id"] == held["id"] and following["lease_expires_at"] is not None
    assert following["progress"] == {"done_today": 1, "done": 1, "remaining": 17, "skipped": 0}
    assert "phase" not in following and following["neighbours"][0]["image_url"].startswith("/api/frames/")
    assert _my_leases(db, tokens["a1"]) == [held["id"]]
    assert _next(a1)["id"] == held["id"]  # asking again gives the leased frame
    # A refused vote leases nothing: the transaction rolls back as a whole.
    late = make_user(db, "late")
    for c in (a2, a3):
        assert c.put(f"/api/frames/{first['id']}/vote?next=1", json={"label": "I"}).status_code == 200
    r = client_for(app, late).put(f"/api/frames/{first['id']}/vote?next=1", json={"label": "I"})
    assert r.status_code == 409 and _my_leases(db, late) == []
    r = a4.put(f"/api/frames/{held['id']}/vote?next=1", json={"label": "Q"})
    assert r.status_code == 422 and _my_leases(db, a4_token) == [held["id"]]
    # Changing an earlier vote (a revisit) also answers with the next frame.
    r = a1.put(f"/api/frames/{first['id']}/vote?next=1", json={"label": "N"}).json()
    assert r["changed"] and r["next"]["id"] == held["id"]
    # Skip with next: the skipped frame is not handed out again.
    r = a1.post(f"/api/frames/{held['id']}/skip?next=1")
    assert r.status_code == 200 and r.json()["next"]["id"] not in (first["id"], held["id"])
    # Without ?next the answers keep their old shape.
    assert "next" not in a4.put(f"/api/frames/{held['id']}/vote", json={"label": "I"}).json()
    assert a2.post(f"/api/frames/{held['id']}/skip").json() == {"ok": True}


def test_vote_with_next_until_the_queue_is_empty_keeps_exactly_k(app, db, toy_project, tokens) -> None:
    clients = {n: client_for(app, tokens[n]) for n in ("a1", "a2", "a3", "researcher")}
    current = {n: _next(c) for n, c in clients.items()}
    seen: dict[str, list[int]] = defaultdict(list)
    while any(current.values()):
        for name, c in clients.items():
            frame = current[name]
            if frame is None:
                continue
            seen[name].append(frame["id"])
            r = c.put(f"/api/frames/{frame['id']}/vote?next=1", json={"label": "C"})
            assert r.status_code == 200, r.text
            current[name] = r.json()["next"]
    assert all(len(ids) == len(set(ids)) for ids in seen.values())
    assert sum(len(ids) for ids in seen.values()) == 18 * 3
    with db.read() as s:
        frames = s.exec(select(Frame)).all()
        rows = s.exec(select(Vote.frame_id, Vote.user_id, Vote.slot)).all()
    per_frame = defaultdict(list)
    for fid, uid, slot in rows:
        per_frame[fid].append((uid, slot))
    assert all(len({u for u, _ in per_frame[f.id]}) == 3 and sorted(s for _, s in per_frame[f.id]) == [0, 1, 2]
               for f in frames)
    assert votes.consensus_mismatches(db, frames[0].project_id) == []
    assert all(_my_leases(db, tokens[n]) == [] for n in clients)


def _refuse_consensus_updates(db, on: bool) -> None:  # type: ignore[no-untyped-def]
    """A trigger that makes every UPDATE of a consensus row fail, as a real database error (no mock): the
    consensus recomputation after a k change is then the step that fails."""
    from sqlalchemy import text

    if db.is_sqlite:
        statements = (["CREATE TRIGGER refuse_consensus_update BEFORE UPDATE ON consensus "
                       "BEGIN SELECT RAISE(ABORT, 'consensus updates refused'); END"] if on
                      else ["DROP TRIGGER IF EXISTS refuse_consensus_update"])
    else:
        statements = (["CREATE FUNCTION refuse_consensus_update() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN "
                       "RAISE EXCEPTION 'consensus updates refused' USING ERRCODE = 'check_violation'; END $$",
                       "CREATE TRIGGER refuse_consensus_update BEFORE UPDATE ON consensus FOR EACH ROW "
                       "EXECUTE FUNCTION refuse_consensus_update()"] if on
                      else ["DROP TRIGGER IF EXISTS refuse_consensus_update ON consensus",
                            "DROP FUNCTION IF EXISTS refuse_consensus_update()"])
    with db.engine.begin() as conn:
        for sql in statements:
            conn.execute(text(sql))


def test_changing_k_and_the_consensus_is_one_transaction(db, toy_project, tokens) -> None:
    from sqlalchemy.exc import DBAPIError

    from app.models import Consensus, FrameSlot, Project
    from app.services.projects import update_project
    from app.services.users import user_for_token

    frame_id = 1
    for name in ("a1", "a2"):  # two of k=3 votes: open; with k=2 the same votes resolve
        votes.cast_vote(db, user_for_token(db, tokens[name]).id, frame_id, "I")
    with db.read() as session:
        project = session.exec(select(Project).where(Project.name == "toy")).one()
    _refuse_consensus_updates(db, True)
    try:
        with pytest.raises(DBAPIError, match="consensus updates refused"):
            update_project(db, "toy", k=2)
    finally:
        _refuse_consensus_updates(db, False)
    # the failed recomputation took the k change with it: k, the vote slots and the consensus still agree
    with db.read() as session:
        assert session.get(Project, project.id).k == 3
        assert sorted(session.exec(select(FrameSlot.slot).where(FrameSlot.frame_id == frame_id)).all()) == [0, 1, 2]
        assert session.get(Consensus, frame_id).status == "open"
    assert votes.consensus_mismatches(db, project.id) == []

    update_project(db, "toy", k=2)  # without the trigger both happen
    with db.read() as session:
        assert session.get(Project, project.id).k == 2
        assert session.get(Consensus, frame_id).status == "resolved"
    assert votes.consensus_mismatches(db, project.id) == []
