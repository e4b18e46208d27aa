"""What the Rollouts page starts from (GET /api/rollouts/defaults), the run-time estimate before Start (POST
/api/rollouts/estimate), the majority-baseline flag of artifacts, and the one video setting of a rollout job.

Real registry rows and folders on SQLite: the committed Push-T checkpoint and CNN (with the calibration of
checkpoints/calibrations.json), the tiny policy and CNN of tests/rollouts/conftest.py, and a rollout job run by
the in-process worker for the measured costs."""

from __future__ import annotations

import json

import pytest

from app.core.config import Settings
from app.core.db import Database
from tests.support.app import client_for, make_user
from tests.support.jobs import MAX_STEPS, wait_finished, worse_artifact
from tests.support.paths import ROOT

CALIBRATED = json.loads((ROOT / "checkpoints" / "calibrations.json").read_text())["calibrations"][0]


def test_defaults_pick_the_pusht_pair_with_its_calibrated_mapping_and_never_a_worse_classifier(
        app, db: Database, settings: Settings, researcher: str) -> None:  # type: ignore[no-untyped-def]
    from app.services.artifacts import import_artifact

    client = client_for(app, researcher)
    good = import_artifact(db, settings, ROOT / "checkpoints" / "pusht_cnn")["id"]
    worse = worse_artifact(db, settings, ROOT / "checkpoints" / "pusht_cnn")  # newer than the good one
    d = client.get("/api/rollouts/defaults").json()
    assert d["policy"] == "repo-pusht_lowdim_v2" and d["task"] == "pusht"
    assert d["episodes"] == 10 and d["video_episodes"] == 0 and "max" in d["modes"].split(",")
    assert d["classifiers"] == [good]  # the newest that beats its baseline, not the newest
    assert [f["id"] for f in d["flagged"]] == [worse] and d["flagged"][0]["baseline_accuracy"] == 0.615
    assert d["mapping"] == CALIBRATED["mapping"] and d["max_triple"] is None  # max: the mapping's costliest
    assert d["calibration"]["max_triple"] == "100:heun:sde:tweedie"
    assert d["calibration"]["source"] == "committed" and "300000..300149" in d["calibration"]["text"]
    # the flag on the artifact's own data (list and page)
    listed = {a["id"]: a for a in client.get("/api/artifacts").json()}
    assert listed[worse]["beats_baseline"] is False and listed[good]["beats_baseline"] is True
    assert client.get(f"/api/artifacts/{worse}").json()["beats_baseline"] is False
    # another checkpoint of the same task: the same classifier, but no calibration for that pair
    d = client.get("/api/rollouts/defaults", params={"policy": "repo-pusht_lowdim"}).json()
    assert d["classifiers"] == [good] and d["mapping"] is None and d["calibration"] is None
    assert any("no calibrated mapping" in n for n in d["notes"])
    # Lift: no Push-T classifier fits, none pre-selected
    d = client.get("/api/rollouts/defaults", params={"policy": "repo-lift_lowdim"}).json()
    assert d["task"] == "lift" and d["classifiers"] == [] and d["flagged"] == []
    r = client.get("/api/rollouts/defaults", params={"policy": "repo-nope"})
    assert r.status_code == 404 and "repo-nope" in r.json()["detail"]
    annotator = client_for(app, make_user(db, "ann", "annotator"))
    assert annotator.get("/api/rollouts/defaults").status_code == 403


def test_defaults_follow_a_calibration_job_of_this_checkpoint(app, db: Database, settings: Settings,
                                                              researcher: str, worker, policy_id: str,
                                                              artifact_id: str) -> None:  # type: ignore[no-untyped-def]
    from app.models import Artifact

    with db.write() as session:  # the tiny CNN beats its baseline here whatever its 2 epochs learned
        row = session.get(Artifact, artifact_id)
        row.metrics = {**row.metrics, "accuracy": 0.9, "baseline_accuracy": 0.5}
        session.add(row)
    client = client_for(app, researcher)
    r = client.post("/api/jobs", json={"kind": "calibrate", "params": {
        "policy": policy_id, "classifier": artifact_id, "episodes": 2, "vector": 2, "max_steps": MAX_STEPS,
        "grid": ["1:euler:ode:none"], "tolerance": 0.5}})
    assert r.status_code == 201, r.text
    job_id = r.json()["id"]
    worker()
    assert wait_finished(db, job_id)["status"] == "succeeded"
    d = client.get("/api/rollouts/defaults", params={"policy": policy_id}).json()
    assert d["classifiers"] == [artifact_id]
    cal = d["calibration"]
    assert cal["source"] == "job" and cal["job"] == job_id and cal["mapping_version"] == 2
    assert d["mapping"] is None  # the artifact's own mapping is the calibrated one: nothing to override
    assert cal["max_triple"] and f"job {job_id}" in cal["text"]


def _estimate(client, **params):  # type: ignore[no-untyped-def]
    return client.post("/api/rollouts/estimate", json={"params": params})


def test_estimate_from_stated_defaults_then_from_a_measured_run(app, db: Database, settings: Settings,
                                                                 researcher: str, worker, policy_id: str,
                                                                 artifact_id: str) -> None:  # type: ignore[no-untyped-def]
    from app.services.artifacts import import_artifact

    client = client_for(app, researcher)
    cnn = import_artifact(db, settings, ROOT / "checkpoints" / "pusht_cnn")["id"]
    params = {"policy": "repo-pusht_lowdim_v2", "classifiers": [cnn], "modes": "max,min,adaptive",
              "episodes": 10, "mapping": CALIBRATED["mapping"], "max_triple": "100:heun:sde:tweedie"}
    r = _estimate(client, **params)
    assert r.status_code == 200, r.text
    e = r.json()
    rows = {m["mode"]: m for m in e["modes"]}
    assert set(rows) == {"max", "min", next(m for m in rows if m.startswith("adaptive:"))}
    assert rows["max"]["nfe_per_call"] == 201 and rows["min"]["nfe_per_call"] == 1
    adaptive = next(m for m in e["modes"] if m["mode"].startswith("adaptive:"))
    assert 2 < adaptive["nfe_per_call"] < 26 and "held-out" in adaptive["nfe_source"]
    assert adaptive["classifier_s"] > 0 and rows["max"]["classifier_s"] == 0
    costs = e["costs"]
    assert costs["policy_ms_per_nfe"]["source"].startswith("default")
    assert "latency" in costs["classifier_ms_per_call"][cnn]["source"]
    # the total is the formula applied to the costs it names
    c = costs["calls_per_episode"]["value"]
    expected = 10 * c * 201 * costs["policy_ms_per_nfe"]["value"] / 1000 + 10 * c * 8 * costs["sim_ms_per_step"][
        "value"] / 1000
    assert rows["max"]["seconds"] == pytest.approx(expected, rel=1e-3, abs=0.02)
    assert e["seconds"] == pytest.approx(costs["overhead_s"]["value"] + sum(m["seconds"] for m in e["modes"]),
                                         abs=0.2)
    assert e["text"].startswith("about ")
    # twice the episodes, twice each mode's time; videos add time to every mode
    e2 = _estimate(client, **{**params, "episodes": 20}).json()
    assert e2["modes"][0]["seconds"] == pytest.approx(2 * e["modes"][0]["seconds"], rel=0.01)
    e3 = _estimate(client, **{**params, "video_episodes": 2}).json()
    assert all(m["video_s"] > 0 for m in e3["modes"]) and e3["seconds"] > e["seconds"]

    # after a measured run of the tiny policy, its estimate uses that run's costs
    job = client.post("/api/jobs", json={"kind": "rollout", "params": {
        "policy": policy_id, "classifiers": [artifact_id], "modes": "max,adaptive", "episodes": 2, "vector": 2,
        "max_steps": MAX_STEPS}}).json()
    worker()
    done = wait_finished(db, job["id"])
    assert done["status"] == "succeeded", done["error"]
    view = json.loads((settings.data_dir / "rollouts" / str(job["id"]) / "view.json").read_text())
    summ = view["summary"]["modes"]
    per_nfe = 1000 * sum(s["policy_s_total"] for s in summ.values()) / sum(s["nfe_total"] for s in summ.values())
    e = _estimate(client, policy=policy_id, classifiers=[artifact_id], modes="max,adaptive", episodes=4,
                  vector=2, max_steps=MAX_STEPS).json()
    costs = e["costs"]
    assert f"rollout job {job['id']}" in costs["policy_ms_per_nfe"]["source"]
    assert costs["policy_ms_per_nfe"]["value"] == pytest.approx(per_nfe, rel=1e-3)
    calls = sum(s["calls"] for s in summ.values()) / sum(s["episodes"] for s in summ.values())
    assert costs["calls_per_episode"]["value"] == pytest.approx(calls, rel=1e-3)
    assert f"rollout job {job['id']}" in costs["classifier_ms_per_call"][artifact_id]["source"]
    adaptive = next(m for m in e["modes"] if m["mode"].startswith("adaptive:"))
    assert f"rollout job {job['id']}" in adaptive["nfe_source"]
    assert f"rollout job {job['id']}" in costs["overhead_s"]["source"]


def test_estimate_refuses_bad_input_like_a_submission(app, db: Database, researcher: str,
                                                      policy_id: str) -> None:  # type: ignore[no-untyped-def]
    client = client_for(app, researcher)
    cases = [({"policy": policy_id, "episodes": 0}, "params.episodes"),
             ({"policy": "repo-nope"}, "params.policy"),
             ({"policy": policy_id, "modes": "max,sideways"}, "params.modes"),
             ({"policy": policy_id, "modes": "adaptive"}, "adaptive needs at least one classifier"),
             ({"policy": policy_id, "surprise": 1}, "unknown parameter(s) surprise")]
    for params, needle in cases:
        r = _estimate(client, **params)
        assert r.status_code == 422 and needle in r.json()["detail"], (params, r.text)
    r = client.post("/api/rollouts/estimate", json={"params": [1, 2]})
    assert r.status_code == 422 and isinstance(r.json()["detail"], str)
    r = client.post("/api/rollouts/estimate", json={"params": {}, "extra": 1})
    assert r.status_code == 422
    assert client.get("/api/jobs").json() == []  # nothing was started
    annotator = client_for(app, make_user(db, "ann", "annotator"))
    assert _estimate(annotator, policy=policy_id).status_code == 403


def test_one_video_setting(app, db: Database, researcher: str, policy_id: str) -> None:  # type: ignore[no-untyped-def]
    client = client_for(app, researcher)
    base = {"policy": policy_id, "modes": "max", "episodes": 1, "max_steps": MAX_STEPS}
    job = client.post("/api/jobs", json={"kind": "rollout", "params": {**base, "video_episodes": 3}}).json()
    assert job["params"]["video"] is True and job["params"]["video_episodes"] == 3
    job = client.post("/api/jobs", json={"kind": "rollout", "params": {**base, "video_episodes": 0}}).json()
    assert job["params"]["video"] is False
    job = client.post("/api/jobs", json={"kind": "rollout", "params": {**base, "video_episodes": None}}).json()
    assert job["params"]["video"] is True and job["params"]["video_episodes"] is None  # every episode
    r = client.post("/api/jobs", json={"kind": "rollout", "params": {**base, "video_episodes": -1}})
    assert r.status_code == 422 and "params.video_episodes" in r.json()["detail"], r.text
