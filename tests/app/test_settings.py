"""Project settings: the consensus rule named as what it is, the label set, guidelines and examples, who may
label, k against the number of annotators, presets; bad input is a clear 4xx."""

from __future__ import annotations

import pytest

from app.models import UNSURE
from app.services import votes
from app.services.consensus import resolve
from tests.support.app import client_for, make_user, write_toy_store


def test_strict_majority_and_plurality_are_named_as_what_they_are() -> None:
    five = ["N", "N", "G", "S", "C"]  # 2 of 5: the most votes, not a majority
    r = resolve(five, 5, rule="majority")
    assert (r.status, r.reason) == ("review", "no majority")
    r = resolve(five, 5, rule="plurality")
    assert (r.status, r.label, r.method) == ("resolved", "N", "plurality")
    r = resolve(five, 5, rule="plurality", min_share=0.5)
    assert (r.status, r.reason) == ("review", "below minimum share")
    assert resolve(five, 5, rule="plurality", min_share=0.4).method == "plurality"  # exactly 40 %
    assert resolve(["N", "N", "N", "G", "S"], 5, rule="majority").method == "majority"
    assert resolve(["N", "N", "I"], 3, rule="majority").method == "majority"
    assert resolve(["N", "N", UNSURE, UNSURE], 4, rule="majority").reason == "unsure"
    assert resolve(["N", "N", "G", UNSURE], 4, rule="majority").reason == "no majority"  # unsure votes count


@pytest.fixture
def five(app, db, toy_project, tokens):  # type: ignore[no-untyped-def]
    """Five annotators (a1..a5) and the admin's client; the toy project at k = 5."""
    tokens = {**tokens, "a4": make_user(db, "a4"), "a5": make_user(db, "a5")}
    admin = client_for(app, tokens["admin"])
    assert admin.patch("/api/projects/toy", json={"k": 5}).status_code == 200
    return tokens, admin


def test_changing_the_rule_recomputes_the_consensus(app, db, five) -> None:
    tokens, admin = five
    for name, label in zip(["a1", "a2", "a3", "a4", "a5"], ["N", "N", "G", "S", "C"], strict=True):
        assert client_for(app, tokens[name]).put("/api/frames/1/vote", json={"label": label}).status_code == 200
    res = client_for(app, tokens["researcher"])
    project = res.get("/api/projects/toy").json()
    assert project["consensus"]["rule"] == "majority" and "more than half" in project["consensus"]["text"]
    review = res.get("/api/projects/toy/review").json()
    assert [(f["id"], f["reason"]) for f in review["frames"]] == [(1, "no majority")]

    r = admin.patch("/api/projects/toy", json={"consensus": {"rule": "plurality"}})
    assert r.status_code == 200 and r.json()["consensus"]["text"] == "plurality: the most votes"
    c = res.get("/api/frames/1").json()["consensus"]
    assert (c["status"], c["label"], c["method"]) == ("resolved", "N", "plurality")
    r = admin.patch("/api/projects/toy", json={"consensus": {"rule": "plurality", "min_share": 0.5}})
    assert "at least 50% of them" in r.json()["consensus"]["text"]
    assert res.get("/api/projects/toy/review").json()["frames"][0]["reason"] == "below minimum share"
    assert votes.consensus_mismatches(db, 1) == []
    for body in ({"consensus": {"rule": "mode"}}, {"consensus": {"rule": "plurality", "min_share": 1.5}}):
        r = admin.patch("/api/projects/toy", json=body)
        assert r.status_code == 422 and isinstance(r.json()["detail"], str)


def test_bad_settings_are_refused_with_a_message(app, db, five) -> None:
    tokens, admin = five
    cases = [
        ({"guidelines": "Look at the disk.<script>alert(1)</script>"}, 422, "HTML is not allowed"),
        ({"guidelines": "[click](javascript:alert(1))"}, 422, "javascript:"),
        ({"labels": [{"letter": "I", "description": '<img src=x onerror="alert(1)">'}]}, 422, "HTML"),
        ({"k": 6}, 422, "only 5 active accounts"),
        ({"labellers": ["a1", "nobody"]}, 422, "no account named 'nobody'"),
        ({"labellers": ["a1", "a2"]}, 422, "k: each frame needs 5 votes"),
        ({"labels": [{"letter": "I", "examples": [99999]}]}, 422, "not frames of project"),
    ]
    for body, status, words in cases:
        r = admin.patch("/api/projects/toy", json=body)
        assert r.status_code == status and words in r.json()["detail"], (body, r.text)
    assert admin.get("/api/projects/toy").json()["guidelines"] == ""  # nothing half-written
    # letters are fixed once a vote exists; descriptions are not
    client_for(app, tokens["a1"]).put("/api/frames/1/vote", json={"label": "I"})
    r = admin.patch("/api/projects/toy", json={"labels": [{"letter": x} for x in "INGSC"]})
    assert r.status_code == 409 and "letters cannot change" in r.json()["detail"]
    labels = admin.get("/api/projects/toy").json()["labels"]
    labels[0] = {**labels[0], "description": "The disk is **far** from the T.", "examples": [2, 3]}
    r = admin.patch("/api/projects/toy", json={"labels": labels, "guidelines": "## Push-T\n\n- a < b is fine"})
    assert r.status_code == 200, r.text
    project = client_for(app, tokens["a2"]).get("/api/projects/toy").json()
    assert project["labels"][0]["examples"] == [2, 3] and project["guidelines"].startswith("## Push-T")
    # a label set given without examples (an older client) keeps them
    bare = [{"letter": x["letter"], "name": x["name"], "description": x["description"]} for x in project["labels"]]
    assert admin.patch("/api/projects/toy", json={"labels": bare}).json()["labels"][0]["examples"] == [2, 3]
    assert client_for(app, tokens["researcher"]).patch("/api/projects/toy", json={"guidelines": "x"}).status_code == 403


def test_who_may_label(app, db, five) -> None:
    tokens, admin = five
    r = admin.patch("/api/projects/toy", json={"labellers": ["a1", "a2", "a3"], "k": 3})
    assert r.status_code == 200 and r.json()["labellers"] == ["a1", "a2", "a3"]
    a4 = client_for(app, tokens["a4"])
    for response in (a4.get("/api/projects/toy/next"), a4.put("/api/frames/1/vote", json={"label": "I"}),
                     a4.post("/api/frames/1/skip"),
                     a4.put("/api/episodes/1/timeline", json={"segments": [{"start": 0, "end": 5, "label": "I"}]})):
        assert response.status_code == 403 and "not one of the annotators" in response.json()["detail"]
    assert client_for(app, tokens["a1"]).get("/api/projects/toy/next").status_code == 200
    # the stuck-frame count follows the list: a3 skips, a1 and a2 vote -> stuck (a4 and a5 may not label)
    for name in ("a1", "a2"):
        client_for(app, tokens[name]).put("/api/frames/2/vote", json={"label": "I"})
    client_for(app, tokens["a3"]).post("/api/frames/2/skip")
    assert client_for(app, tokens["researcher"]).get("/api/projects/toy/stuck").json()["annotators"] == 3
    assert client_for(app, tokens["researcher"]).get("/api/projects/toy").json()["counts"]["stuck"] == 1
    assert admin.patch("/api/projects/toy", json={"labellers": None}).json()["labellers"] is None
    assert a4.get("/api/projects/toy/next").status_code == 200
    assert client_for(app, tokens["researcher"]).get("/api/projects/toy").json()["counts"]["stuck"] == 0


def test_presets_describe_each_task(app, db, settings, tokens, tmp_path) -> None:
    from app.services.imports import import_path

    presets = {p["name"]: p for p in client_for(app, tokens["a1"]).get("/api/label-presets").json()}
    assert set(presets) == {"paper", "pusht", "lift"}
    pusht = {x["letter"]: x["description"] for x in presets["pusht"]["labels"]}
    lift = {x["letter"]: x["description"] for x in presets["lift"]["labels"]}
    assert "Does not occur on Push-T" in pusht["G"] and "touches the T" in pusht["C"]
    assert "Does not occur on Lift" in lift["C"] and "between the open fingers" in lift["G"]
    assert "needle" not in " ".join(pusht.values()) + presets["pusht"]["guidelines"]
    # a project an import creates gets the preset of the recorded task
    store = write_toy_store(tmp_path / "pusht-store", episodes=1, steps=20, env="pusht")
    import_path(db, settings, "pushy", store, every=10, adaptive=False, create=True)
    project = client_for(app, tokens["a1"]).get("/api/projects/pushy").json()
    assert project["labels"][2]["description"] == pusht["G"] and "Push-T" in project["guidelines"]
