"""Sharded rollout and calibrate jobs through the queue (SQLite + SqliteHuey): the pooled result equals the
unsharded job's episode by episode, the shards are child jobs listed under their parent, one worker runs them
all without deadlock, cancel reaches the shards, and a worker killed mid-shard loses only that shard."""

from __future__ import annotations

import json

import pytest

from app.core.config import Settings
from app.core.db import Database
from app.jobs.service import get_job, list_jobs
from tests.support.app import client_for
from tests.support.jobs import MAX_STEPS, wait_finished, wait_for, wait_job_dir_removed

SMALL = {"modes": "max,adaptive,random", "episodes": 2, "inference_seeds": [0, 1], "vector": 1,
         "max_steps": MAX_STEPS}


def _submit(client, kind: str, params: dict) -> dict:  # type: ignore[no-untyped-def]
    r = client.post("/api/jobs", json={"kind": kind, "params": params})
    assert r.status_code == 201, r.text
    return r.json()


def _result(settings: Settings, job_id: int) -> dict:
    return json.loads((settings.data_dir / "rollouts" / str(job_id) / "result.json").read_text())


def test_sharded_rollout_job_equals_the_unsharded_one(app, db: Database, settings: Settings, researcher: str,
                                                      worker, policy_id: str, artifact_id: str) -> None:
    from policy.runtime import compare_episodes

    client = client_for(app, researcher)
    base = {**SMALL, "policy": policy_id, "classifiers": [artifact_id], "video": True, "video_episodes": 1,
            "video_size": 32}
    whole = _submit(client, "rollout", base)
    sharded = _submit(client, "rollout", {**base, "shards": 2})
    r = client.post("/api/jobs", json={"kind": "rollout-shard", "params": {"policy": policy_id}})
    assert r.status_code == 422 and "created by its parent" in r.json()["detail"]
    worker(threads=1)  # one worker: the parent runs its own shards (no deadlock)
    for job in (whole, sharded):
        done = wait_finished(db, job["id"], timeout=600)
        assert done["status"] == "succeeded", done
    a, b = _result(settings, whole["id"]), _result(settings, sharded["id"])
    diff = compare_episodes(a, b)
    assert diff["identical"], json.dumps(diff)
    assert b["order"] == a["order"] and len(b["shards"]) == 2
    # the shards: two for the base modes, two for random (from the pooled adaptive counts), under their parent
    shards = client.get(f"/api/jobs?parent={sharded['id']}").json()
    assert sorted(s["shard_key"] for s in shards) == ["base-1", "base-2", "derived-1", "derived-2"]
    assert {s["status"] for s in shards} == {"succeeded"} and {s["kind"] for s in shards} == {"rollout-shard"}
    assert all(j["parent_id"] is None for j in client.get("/api/jobs").json())  # the list shows runs, not shards
    assert len(get_job(db, sharded["id"], log_after=None)["shards"]) == 4
    # the videos the unsharded run made: the first env seed of inference seed 0, every mode
    va = sorted(v["file"] for v in client.get(f"/api/rollouts/{whole['id']}").json()["videos"])
    vb = sorted(v["file"] for v in client.get(f"/api/rollouts/{sharded['id']}").json()["videos"])
    assert va == vb and len(va) == len(a["order"])
    assert client.get(f"/api/rollouts/{sharded['id']}/videos/0.mp4").status_code == 200
    wait_job_dir_removed(settings, sharded["id"])  # shard outputs go with the parent


def test_sharded_calibrate_job_chooses_the_unsharded_mapping(app, db: Database, settings: Settings,
                                                             researcher: str, worker, policy_id: str,
                                                             artifact_id: str) -> None:
    client = client_for(app, researcher)
    base = {"policy": policy_id, "classifier": artifact_id, "episodes": 2, "inference_seeds": [0, 1], "vector": 1,
            "max_steps": MAX_STEPS, "grid": ["1:euler:ode:none"], "tolerance": 0.5, "flat": False,
            "dry_run": True}
    whole = _submit(client, "calibrate", base)
    sharded = _submit(client, "calibrate", {**base, "shards": 2})
    worker(threads=2)
    a, b = (wait_finished(db, j["id"], timeout=600) for j in (whole, sharded))
    assert a["status"] == b["status"] == "succeeded", (a, b)
    assert b["result"]["mapping"] == a["result"]["mapping"]
    assert b["result"]["baseline"] == a["result"]["baseline"]
    kids = list_jobs(db, parent=sharded["id"], limit=500)
    assert kids and {k["kind"] for k in kids} == {"calibrate-shard"} and {k["status"] for k in kids} == {"succeeded"}


def test_cancel_of_a_sharded_rollout_cancels_its_shards(app, db: Database, settings: Settings, researcher: str,
                                                        worker, policy_id: str) -> None:
    client = client_for(app, researcher)
    job = _submit(client, "rollout", {"policy": policy_id, "modes": "max", "episodes": 6, "vector": 1,
                                      "max_steps": 300, "max_triple": "50:heun:sde:none", "shards": 3})
    worker(threads=1)
    wait_for(lambda: any(s["status"] == "running" for s in get_job(db, job["id"], log_after=None)["shards"]),
             timeout=300, what="a shard to run")
    assert client.post(f"/api/jobs/{job['id']}/cancel").status_code == 200
    done = wait_finished(db, job["id"], timeout=300)
    assert done["status"] == "cancelled", done
    kids = wait_for(lambda: (k := list_jobs(db, parent=job["id"])) and all(s["finished"] for s in k) and k,
                    timeout=120, what="the shards to finish")
    assert {s["status"] for s in kids} == {"cancelled"}, kids


@pytest.mark.timeout(1500)  # two worker processes start (torch imports) and a shard runs twice
def test_a_worker_killed_mid_shard_loses_only_that_shard(app, db: Database, settings: Settings, researcher: str,
                                                          worker_process, policy_id: str) -> None:
    """Two worker processes; the one running a shard (not the parent) is killed with SIGKILL: the reaper requeues
    that shard, the parent runs it again, the other shard's result is kept, and the run is complete."""
    client = client_for(app, researcher)
    job = _submit(client, "rollout", {"policy": policy_id, "modes": "max", "episodes": 4, "vector": 1,
                                      "max_steps": 150, "max_triple": "25:heun:sde:none", "shards": 2})
    procs = [worker_process(), worker_process()]

    def victim():  # type: ignore[no-untyped-def]
        parent = get_job(db, job["id"], log_after=None)
        if parent["status"] != "running":
            return None
        for s in parent["shards"]:
            if s["status"] == "running" and s["worker_id"] != parent["worker_id"]:
                return s
        return None

    shard = wait_for(victim, timeout=600, what="a shard running on the other worker")
    proc = next(p for p in procs if f":{p.pid}:" in shard["worker_id"])
    proc.kill9()
    done = wait_finished(db, job["id"], timeout=900)
    assert done["status"] == "succeeded", done
    kids = {s["shard_key"]: s for s in get_job(db, job["id"], log_after=None)["shards"]}
    assert kids[shard["shard_key"]]["attempts"] == 2 and kids[shard["shard_key"]]["status"] == "succeeded"
    assert [s["attempts"] for k, s in kids.items() if k != shard["shard_key"]] == [1]
    result = _result(settings, job["id"])
    assert [(e["sample_seed"], e["seed"]) for e in result["modes"]["max"]["episodes"]] == \
        [(0, 100000 + i) for i in range(4)]


def test_the_cli_submits_a_sharded_rollout_when_a_worker_is_up(db: Database, settings: Settings, worker,
                                                                policy_id: str, monkeypatch, tmp_path) -> None:
    """`dasip rollout --ckpt pol-... --shards 2` with a live worker: a sharded job on the queue, its result
    copied to --json."""
    from typer.testing import CliRunner

    from app.cli import commands_rollout  # noqa: F401  (registers the command)
    from app.cli.groups import root
    from app.core.config import reset_settings_cache

    for key, value in (("DASIP_DATA_DIR", str(settings.data_dir)), ("DASIP_DATABASE_URL", settings.database_url),
                       ("DASIP_QUEUE_URL", settings.queue_url), ("DASIP_QUEUE_NAME", settings.extra["queue_name"])):
        monkeypatch.setenv(key, value)
    reset_settings_cache()
    worker(threads=1)
    out = tmp_path / "r.json"
    res = CliRunner().invoke(root, ["rollout", "--ckpt", policy_id, "--modes", "max", "--episodes", "2",
                                    "--vector", "1", "--max-steps", str(MAX_STEPS), "--shards", "2", "--json",
                                    str(out), "--quiet"], catch_exceptions=False)
    reset_settings_cache()
    assert res.exit_code == 0, res.output
    result = json.loads(out.read_text())
    assert len(result["shards"]) == 2 and result["checkpoint"]["policy"] == policy_id
    jobs = list_jobs(db, kind="rollout")
    assert len(jobs) == 1 and jobs[0]["params"]["shards"] == 2 and len(list_jobs(db, parent=jobs[0]["id"])) == 2
