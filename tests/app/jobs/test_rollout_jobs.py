"""policy-train, rollout and calibrate jobs through the queue (a real in-process worker on SQLite + SqliteHuey):
a trained checkpoint is listed, a calibration writes a new mapping version that still passes its sha256 checks,
a running rollout is cancelled, bad parameters are 422 naming the parameter, annotators get 403."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from app.core.config import Settings
from app.core.db import Database
from tests.support.app import client_for, make_user
from tests.support.jobs import MAX_STEPS, wait_finished, wait_for, wait_job_dir_removed


@pytest.fixture
def backend() -> str:
    return "sqlite"  # the job stack itself is tested on both backends by the other job tests


def _from_jobs(client) -> list[dict]:  # type: ignore[no-untyped-def]
    # the repo's committed checkpoints (checkpoints/*_lowdim) are listed too, read-only: not what these tests count
    return [p for p in client.get("/api/policies").json() if p["source"] != "repo"]


def _submit(client, kind: str, params: dict) -> dict:  # type: ignore[no-untyped-def]
    r = client.post("/api/jobs", json={"kind": kind, "params": params})
    assert r.status_code == 201, r.text
    return r.json()


def test_policy_train_job_lists_its_checkpoint(app, db: Database, settings: Settings, researcher: str, worker,
                                               toy_store: Path) -> None:
    shutil.copytree(toy_store, settings.datasets_dir / "toy-store")
    client = client_for(app, researcher)
    stores = client.get("/api/policies/datasets").json()
    assert [(s["name"], s["trainable"]) for s in stores] == [("toy-store", True)]
    r = client.post("/api/jobs", json={"kind": "policy-train", "params": {"datasets": ["nope"]}})
    assert r.status_code == 422 and "params.datasets[0]" in r.json()["detail"], r.text
    job = _submit(client, "policy-train", {"datasets": ["toy-store"], "epochs": 2, "batch_size": 16,
                                           "down_dims": [8, 16], "kernel_size": 3, "name": "toy policy"})
    assert _from_jobs(client) == []  # nothing listed before the job succeeded
    worker()
    done = wait_finished(db, job["id"])
    assert done["status"] == "succeeded", done
    pid = done["result"]["policy"]
    listed = _from_jobs(client)
    assert [(p["id"], p["name"], p["job_id"], p["source"]) for p in listed] == [(pid, "toy policy", job["id"], "job")]
    assert listed[0]["config"]["task"] == "toy" and listed[0]["train"]["epochs"] == 2
    folder = settings.data_dir / "policies" / pid
    assert (folder / "model.safetensors").is_file() and not (folder / "train_state.pt").exists()
    detail = client.get(f"/api/policies/{pid}").json()
    assert "model.safetensors" in detail["files"] and detail["has_loss_png"]
    assert client.get(f"/api/policies/{pid}/loss.png").headers["content-type"] == "image/png"
    wait_job_dir_removed(settings, job["id"])  # the job's checkpoint folder goes with the job


def test_calibrate_job_writes_a_new_mapping_version(app, db: Database, settings: Settings, researcher: str,
                                                    worker, policy_id: str, artifact_id: str) -> None:
    from app.models import Artifact
    from classifiers.artifact import read_manifest

    client = client_for(app, researcher)
    before = read_manifest(settings.artifacts_dir / artifact_id).mapping
    job = _submit(client, "calibrate", {"policy": policy_id, "classifier": artifact_id, "episodes": 2, "vector": 2,
                                        "max_steps": MAX_STEPS, "grid": ["1:euler:ode:none"], "tolerance": 0.5,
                                        "verify": False})
    worker()
    done = wait_finished(db, job["id"])
    assert done["status"] == "succeeded", done
    assert done["result"]["written"] == {"artifact": artifact_id, "mapping_version": 2, "previous_version": 1}
    manifest = read_manifest(settings.artifacts_dir / artifact_id)  # verify=True: every sha256 still holds
    assert manifest.mapping_version == 2 and manifest.mapping == done["result"]["mapping"]
    assert manifest.metrics["mapping_history"][0]["mapping"] == before
    with db.read() as session:
        assert session.get(Artifact, artifact_id).mapping_version == 2
    art = client.get(f"/api/artifacts/{artifact_id}").json()
    assert art["damaged"] is False and art["mapping_version"] == 2
    view = client.get(f"/api/rollouts/{job['id']}").json()
    assert view["kind"] == "calibrate" and set(view["evidence"]["labels"]) == set(manifest.classes)
    evidence = json.loads(client.get(f"/api/rollouts/{job['id']}/files/calibration.json").content)
    assert evidence["mapping"] == manifest.mapping and evidence["checkpoint"] == policy_id
    assert str(settings.data_dir) not in json.dumps(evidence)
    assert evidence["replayed_runs"] == 0  # one attempt: every run was made


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_a_calibration_handed_back_mid_run_resumes_from_its_journal(app, db: Database, settings: Settings,
                                                                     researcher: str, worker, policy_id: str,
                                                                     artifact_id: str) -> None:
    """A worker that stops during the calibration's second run hands the job back; the next attempt replays
    the finished all-max run from the journal in the job's checkpoint folder instead of running it again."""
    from app.jobs import service

    client = client_for(app, researcher)
    job = _submit(client, "calibrate", {"policy": policy_id, "classifier": artifact_id, "episodes": 2, "vector": 1,
                                        "max_steps": 160, "grid": ["1:euler:ode:none"], "dry_run": True})
    first = worker()
    wait_for(lambda: "all labels at max:" in (service.get_job(db, job["id"])["message"] or ""), 300,
             what="the all-max run finished")
    first.stop()
    assert service.get_job(db, job["id"])["status"] == "queued"
    journal = settings.jobs_dir / str(job["id"]) / "checkpoint" / "calibration-journal.jsonl"
    assert len(journal.read_text().splitlines()) == 2  # the fingerprint and the all-max run
    worker()
    done = wait_finished(db, job["id"], timeout=300)
    assert done["status"] == "succeeded", done
    evidence = json.loads(client.get(f"/api/rollouts/{job['id']}/files/calibration.json").content)
    assert evidence["replayed_runs"] == 1 and evidence["combined"]["episodes"] == 2
    assert not journal.exists()  # it went with the finished job's folder


def test_rollout_cancel_leaves_no_result(app, db: Database, settings: Settings, researcher: str, worker,
                                         policy_id: str) -> None:
    client = client_for(app, researcher)
    job = _submit(client, "rollout", {"policy": policy_id, "modes": "max", "episodes": 200, "vector": 1})
    worker()
    wait_for(lambda: client.get(f"/api/jobs/{job['id']}").json()["status"] == "running", 60, what="running")
    assert client.post(f"/api/jobs/{job['id']}/cancel").status_code == 200
    done = wait_finished(db, job["id"], timeout=60)
    assert done["status"] == "cancelled", done
    assert not (settings.data_dir / "rollouts" / str(job["id"])).exists()
    r = client.get(f"/api/rollouts/{job['id']}")
    assert r.status_code == 409 and "cancelled" in r.json()["detail"]


def test_bad_params_are_422_and_annotators_403(app, db: Database, settings: Settings, researcher: str,
                                               policy_id: str, artifact_id: str) -> None:
    client = client_for(app, researcher)
    cases = [
        ("rollout", {"policy": "pol-0000000000000000"}, "params.policy"),
        ("rollout", {"policy": policy_id, "modes": "max,fastest"}, "params.modes"),
        ("rollout", {"policy": policy_id, "modes": "max,adaptive"}, "params.modes"),  # adaptive needs a classifier
        ("rollout", {"policy": policy_id, "classifiers": ["art-0000000000000000"]}, "params.classifiers[0]"),
        ("rollout", {"policy": policy_id, "modes": "fixed:3:leapfrog:ode"}, "params.modes"),
        ("rollout", {"policy": policy_id, "env": "lift"}, "params.env"),
        ("rollout", {"policy": policy_id, "episodes": 0}, "params.episodes"),
        ("rollout", {"policy": policy_id, "action_steps": 16}, "params.action_steps"),  # horizon 16
        ("calibrate", {"policy": policy_id, "classifier": artifact_id, "action_steps": 0}, "params.action_steps"),
        ("rollout", {"policy": policy_id, "classifiers": [artifact_id], "escalate": "E:0"}, "params.escalate"),
        ("rollout", {"policy": policy_id, "classifiers": [artifact_id], "escalate": "Q:3"}, "params.escalate"),
        ("rollout", {"policy": policy_id, "classifiers": [artifact_id], "escalate": "E:3",
                     "escalate_triple": "3:warp:ode"}, "params.escalate_triple"),
        ("rollout", {"policy": policy_id, "classifiers": [artifact_id], "mapping": {"I": "1:euler:ode"}},
         "params.mapping"),
        ("rollout", {"policy": policy_id, "modes": "max", "mapping": {"I": "1:euler:ode@0"}}, "params.mapping"),
        ("rollout", {"policy": policy_id, "modes": "max", "mapping": dict.fromkeys("INGSCE", "1:euler:ode@16")},
         "params.mapping: entry 'I': 1:euler:ode:none@16 executes 16 actions per call"),
        ("rollout", {"policy": policy_id, "modes": "fixed:1:euler:ode@16"}, "params.modes"),
        ("calibrate", {"policy": policy_id, "classifier": artifact_id, "horizons": [16]}, "params.horizons"),
        ("calibrate", {"policy": policy_id, "classifier": artifact_id, "seed": 100010}, "params.seed"),
        ("calibrate", {"policy": policy_id, "classifier": artifact_id, "grid": ["7:nope:ode"]}, "params.grid[0]"),
        ("calibrate", {"policy": policy_id}, "params.classifier"),
        ("calibrate", {"policy": policy_id, "classifier": artifact_id, "escalate": "Q:2"}, "params.escalate"),
        ("calibrate", {"policy": policy_id, "classifier": artifact_id, "min_share": 0.05, "verify": False},
         "params.min_share"),
        ("calibrate", {"policy": policy_id, "classifier": artifact_id, "min_share": 1.0}, "params.min_share"),
        ("calibrate", {"policy": policy_id, "classifier": artifact_id, "margin_se": 6}, "params.margin_se"),
        ("calibrate", {"policy": policy_id, "classifier": artifact_id, "backoff_slack": -1}, "params.backoff_slack"),
        ("calibrate", {"policy": policy_id, "classifier": artifact_id, "backoff_slack": 0.5},
         "params.backoff_slack"),
        ("rollout", {"policy": policy_id, "modes": "max", "episodes": "5"}, "params.episodes: must be an integer"),
        ("rollout", {"policy": policy_id, "modes": "max", "inference_seeds": [1, 1]}, "params.inference_seeds"),
        ("rollout", {"policy": policy_id, "modes": "max", "classifier_names": ["x"]},
         "params.classifier_names: cannot be set through the web API"),
        ("rollout", {"policy": policy_id, "modes": "max", "video_dir": "/tmp"}, "params: unknown parameter(s) video_dir"),
        ("calibrate", {"policy": policy_id, "classifier": "x"}, "params.classifier: 'x' is not an artifact id"),
        ("calibrate", {"policy": policy_id, "classifier": artifact_id, "flat": "no"},
         "params.flat: must be true or false"),
        ("rollout", {"policy": policy_id, "modes": "max,frontier:5:euler:ode"},
         "params.modes: 'frontier:5:euler:ode': frontier takes no argument"),
        ("policy-train", {}, "params"),
        ("policy-train", {"project": "nope"}, "params.project"),
        ("policy-train", {"datasets": ["x"], "interpolant": "cosine"}, "params.interpolant: must be one of"),
        ("policy-train", {"datasets": ["x"], "down_dims": [8], "policy": {"down_dims": [16]}},
         "params.policy: ['down_dims'] given twice"),
    ]
    for kind, params, where in cases:
        r = client.post("/api/jobs", json={"kind": kind, "params": params})
        assert r.status_code == 422 and r.json()["detail"].startswith(where), (kind, params, r.text)
    with db.read() as session:
        from app.models import Job

        assert session.exec(__import__("sqlmodel").select(Job)).all() == []  # no job from a bad request
    annotator = client_for(app, make_user(db, "ann"))
    r = annotator.post("/api/jobs", json={"kind": "rollout", "params": {"policy": policy_id}})
    assert r.status_code == 403
    for path in ("/api/policies", "/api/rollouts", f"/api/policies/{policy_id}", "/api/rollouts/1"):
        assert annotator.get(path).status_code == 403, path
    page = annotator.get("/rollouts", headers={"accept": "text/html"})
    assert page.status_code == 403 and "researcher" in page.text
    assert client.get("/api/rollouts/1/files/../../dasip.db").status_code == 404
    assert client.get("/api/policies/..%2F..%2Fdasip.db").status_code == 404


def test_the_job_params_are_the_runtime_configuration(app, db: Database, settings: Settings, researcher: str,
                                                       policy_id: str, artifact_id: str) -> None:
    """The rollout, calibrate and policy-train kinds' params are the runtime's and the trainer's models (plus
    the ids and data they resolve): the form's schema lists every setting with its default, and what is
    stored validates as the runtime's configuration again (a request's sample_seeds is read as
    inference_seeds)."""
    from app.jobs.kinds.rollout import CalibrateJob, RolloutJob
    from policy.run_config import TrainConfig
    from policy.runtime import CalibrationConfig, RolloutConfig

    client = client_for(app, researcher)
    kinds = {k["kind"]: k for k in client.get("/api/jobs/kinds").json()}
    for kind, model in (("rollout", RolloutConfig), ("calibrate", CalibrationConfig), ("policy-train", TrainConfig)):
        props = kinds[kind]["schema"]["properties"]
        assert set(model.model_fields) <= set(props), kind
        assert "classifier_names" not in props and "classifier_name" not in props  # resolved by the server
    rollout = kinds["rollout"]["schema"]["properties"]
    assert rollout["inference_seeds"]["default"] == [0] and rollout["episodes"]["minimum"] == 1
    assert rollout["smoothing"]["enum"] == ["none", "grammar", "hysteresis", "grammar+hysteresis"]
    assert kinds["rollout"]["schema"]["required"] == ["policy"]
    job = _submit(client, "rollout", {"policy": policy_id, "classifiers": [artifact_id], "modes": "max,adaptive",
                                      "sample_seeds": [0, 1], "escalate": "E:2", "mapping": "paper"})
    params = client.get(f"/api/jobs/{job['id']}").json()["params"]
    assert params["inference_seeds"] == [0, 1] and "sample_seeds" not in params
    assert params["escalate"] == {"E": 2} and params["mapping"]["C"] == "100:heun:sde:tweedie"
    assert params["env"] == "pusht" and params["classifier_names"] == [f"cnn-{artifact_id[4:10]}"]
    stored = RolloutJob.parse(params)
    assert RolloutConfig.parse(stored.model_dump(include=set(RolloutConfig.model_fields))).inference_seeds == [0, 1]
    assert "frontier" in rollout["modes"]["choices"] and "frontier" not in rollout["modes"]["default"].split(",")
    assert kinds["calibrate"]["schema"]["properties"]["flat"]["default"] is True
    job = _submit(client, "calibrate", {"policy": policy_id, "classifier": artifact_id, "grid": ["1:euler:ode"],
                                        "flat": False})
    params = client.get(f"/api/jobs/{job['id']}").json()["params"]
    assert params["grid"] == ["1:euler:ode:none"] and CalibrateJob.parse(params).classifier == artifact_id
    assert params["flat"] is False and not CalibrateJob.parse(params).flat
    # the execution horizon: both forms accepted, stored as strings
    job = _submit(client, "rollout", {"policy": policy_id, "modes": "fixed:1:euler:ode@4,frontier",
                                      "frontier_action_steps": [12],
                                      "mapping": {**dict.fromkeys("INGSE", "1:euler:ode@12"),
                                                  "C": {"triple": "5:euler:ode", "action_steps": 4}}})
    params = client.get(f"/api/jobs/{job['id']}").json()["params"]
    assert params["mapping"]["I"] == "1:euler:ode:none@12" and params["mapping"]["C"] == "5:euler:ode:none@4"
    assert params["frontier_action_steps"] == [12] and RolloutJob.parse(params).modes.startswith("fixed:1:euler:ode")
    job = _submit(client, "calibrate", {"policy": policy_id, "classifier": artifact_id, "horizons": [12],
                                        "search_triples": False, "flat": False})
    params = client.get(f"/api/jobs/{job['id']}").json()["params"]
    assert params["horizons"] == [12] and params["search_triples"] is False


def test_policy_train_resumes_after_a_graceful_worker_stop(app, db: Database, settings: Settings, researcher: str,
                                                           worker, toy_store: Path) -> None:
    from tests.support.jobs import log_text

    shutil.copytree(toy_store, settings.datasets_dir / "toy-store")
    client = client_for(app, researcher)
    job = _submit(client, "policy-train", {"datasets": ["toy-store"], "epochs": 30, "batch_size": 8,
                                           "checkpoint_every": 1000, "down_dims": [8, 16], "kernel_size": 3})
    first = worker()
    wait_for(lambda: client.get(f"/api/jobs/{job['id']}").json()["progress"] > 0.05, 120, what="training")
    first.stop()
    state = client.get(f"/api/jobs/{job['id']}").json()
    assert state["status"] == "queued" and state["attempts"] == 0, state
    assert (settings.jobs_dir / str(job["id"]) / "checkpoint" / "train_state.pt").is_file()
    assert _from_jobs(client) == []
    worker()
    done = wait_finished(db, job["id"])
    assert done["status"] == "succeeded", done
    assert "resuming the training run" in log_text(db, job["id"])
    assert done["result"]["train"]["epochs"] == 30
    assert [p["id"] for p in _from_jobs(client)] == [done["result"]["policy"]]


def test_repo_checkpoints_are_listed_read_only_and_imports_are_checked(db: Database, settings: Settings,
                                                                       tiny_ckpt: Path, tmp_path: Path) -> None:
    import pytest

    from app.services.errors import Invalid
    from app.services.policies import PolicyDamaged, import_policy, list_policies, policy_folder

    repo = tmp_path / "checkpoints"
    shutil.copytree(tiny_ckpt, repo / "pusht_tiny")
    (repo / "notes").mkdir()  # no config.json: not a checkpoint, not listed
    listed = list_policies(db, settings, repo_dir=repo)
    assert [(p["id"], p["read_only"], p["config"]["task"]) for p in listed] == [("repo-pusht_tiny", True, "pusht")]
    assert policy_folder(db, settings, "repo-pusht_tiny", repo_dir=repo) == repo / "pusht_tiny"
    broken = tmp_path / "broken"
    shutil.copytree(tiny_ckpt, broken)
    (broken / "model.safetensors").write_bytes(b"not weights")
    with pytest.raises(Invalid, match="model.safetensors"):
        import_policy(settings, broken)
    assert not any((settings.data_dir / "policies").glob("pol-*"))  # nothing half-imported
    pid = import_policy(settings, tiny_ckpt)
    (settings.data_dir / "policies" / pid / "normalizer.json").write_text("{}")
    with pytest.raises(PolicyDamaged, match="normalizer.json has changed"):
        policy_folder(db, settings, pid)
