"""The jobs and artifacts API and pages: roles, parameter errors, cancel rights, the registry, downloads, damaged
artifacts, `dasip export model`, `dasip train --inline`."""

from __future__ import annotations

import io
import json
import zipfile

import pytest
from typer.testing import CliRunner

from app.jobs import service
from tests.support.app import client_for, make_user
from tests.support.jobs import wait_finished

FAST = {"epochs": 2, "latency_runs": 3}


@pytest.fixture(scope="module")
def stack(_databases, toy_store, tmp_path_factory):  # type: ignore[no-untyped-def]
    """One SQLite stack for the whole module (the API does not depend on the stack; test_lifecycle covers both):
    settings, app, API clients per role, the toy project and one finished train-cnn job."""
    import dataclasses
    import shutil

    from app.core.db import get_database
    from app.jobs.worker import Worker
    from app.main import create_app
    from tests.support.app import base_settings
    from tests.support.jobs import TIMINGS, forget_stack, labelled_project

    data_dir = tmp_path_factory.mktemp("api") / "data"
    data_dir.mkdir()
    shutil.copyfile(_databases["sqlite"], data_dir / "dasip.db")
    settings = dataclasses.replace(base_settings(data_dir, f"sqlite:///{data_dir / 'dasip.db'}"),
                                   extra={**TIMINGS, "queue_name": "dasip-api-test"})
    db = get_database(settings)
    app = create_app(settings)
    clients = {
        "admin": client_for(app, make_user(db, "boss", "admin")),
        "res": client_for(app, make_user(db, "res", "researcher")),
        "res2": client_for(app, make_user(db, "res2", "researcher")),
        "ann": client_for(app, make_user(db, "ann", "annotator")),
    }
    labelled_project(db, settings, toy_store)
    r = clients["res"].post("/api/jobs", json={"kind": "train-cnn", "params": {"project": "toy", **FAST}})
    assert r.status_code == 201, r.text
    worker = Worker(settings, ["cpu"]).start()
    try:
        job = wait_finished(db, r.json()["id"])
    finally:
        worker.stop()  # later jobs of this module stay queued
    assert job["status"] == "succeeded", job["error"]
    yield {"settings": settings, "db": db, "app": app, "clients": clients, "job": job}
    forget_stack()


@pytest.fixture
def clients(stack):  # type: ignore[no-untyped-def]
    return stack["clients"]


@pytest.fixture
def finished_job(stack):  # type: ignore[no-untyped-def]
    return stack["job"]


@pytest.fixture
def settings(stack):  # type: ignore[no-untyped-def]
    return stack["settings"]


@pytest.fixture
def db(stack):  # type: ignore[no-untyped-def]
    return stack["db"]


@pytest.fixture
def app(stack):  # type: ignore[no-untyped-def]
    return stack["app"]


def test_roles(clients) -> None:
    assert clients["ann"].get("/api/jobs").status_code == 403
    assert clients["ann"].post("/api/jobs", json={"kind": "train-cnn", "params": {"project": "toy"}}).status_code == 403
    assert clients["ann"].get("/api/artifacts").status_code == 403
    assert [j["kind"] for j in clients["res"].get("/api/jobs").json()] == ["train-cnn"]
    kinds = {k["kind"]: k for k in clients["res"].get("/api/jobs/kinds").json()}
    assert {"train-cnn", "train-resnet18", "fewshot-vlm", "lora-vlm"} <= set(kinds)
    # a CLI-only parameter (a server path) is not offered to the web
    assert "model_path" not in kinds["lora-vlm"]["schema"]["properties"]


BAD = [
    ({"project": "toy", "epochs": "many"}, "params.epochs: must be an integer"),
    ({"project": "toy", "epochs": 0}, "params.epochs: must be at least 1"),
    ({"project": "toy", "bogus": 1}, "params: unknown parameter(s) bogus"),
    ({"project": "nope"}, "params.project: no project 'nope'"),
    ({}, "params: give a project"),
    ({"snapshot": "snap-0000000000000000"}, "params.snapshot: no snapshot"),
    ({"project": "toy", "mapping": "fast"}, "params.mapping: unknown preset 'fast'"),
    ({"project": "toy", "mapping": {"I": "1:euler:ode"}}, "params.mapping: no triple for labels"),
    ({"project": "toy", "mapping": {c: "1:warp:ode" for c in "INGSCE"}}, "params.mapping: mapping entry"),
    ({"project": "toy", "dropout": 2}, "params.dropout: must be less than 1, got 2"),
    ({"project": "toy", "class_weighting": 1}, "params.class_weighting: must be true or false, got 1"),
    ({"project": "toy", "color_jitter": [0.2, 0.2, 0.2, 0.9]}, "params.color_jitter: must be [brightness, contrast"),
    ({"project": "toy", "preset": "fast"}, "params.preset: unknown preset 'fast' (known: default, paper)"),
    ({"project": "toy", "data_efficiency": [1]}, "params.data_efficiency: item 0: must be an integer from 2"),
    ({"project": "toy", "pretrained_weights": "w.pth"}, "params.pretrained_weights: cannot be set through the web"),
    ({"project": "toy", "train": {"dropout": 2}}, "params.dropout: must be less than 1, got 2"),
    ({"project": "toy", "epochs": 2, "train": {"epochs": 3}}, "params.epochs: given twice: on its own and in "
                                                              "params.train"),
    ({"project": "toy", "train": {"snapshot_hash": "x"}}, "params.train: unknown trainer parameter(s) "
                                                          "['snapshot_hash']"),
    ({"project": "toy", "train": [1]}, "params.train: must be an object of trainer parameters"),
    ({"project": "toy", "train_params": {}}, "params: unknown parameter(s) train_params"),
]


def test_bad_params_are_a_422_naming_the_parameter(clients) -> None:
    before = len(clients["res"].get("/api/jobs").json())
    for params, expect in BAD:
        r = clients["res"].post("/api/jobs", json={"kind": "train-cnn", "params": params})
        assert r.status_code == 422, (params, r.text)
        assert expect in r.json()["detail"], (params, r.json())
    assert len(clients["res"].get("/api/jobs").json()) == before  # nothing was queued


def test_other_request_errors(clients) -> None:
    r = clients["res"].post("/api/jobs", json={"kind": "train-gpt", "params": {}})
    assert r.status_code == 404 and "no job kind 'train-gpt'" in r.json()["detail"]
    r = clients["res"].post("/api/jobs", json={"kind": "lora-vlm", "params": {"project": "toy", "model_path": "/etc"}})
    assert r.status_code == 422 and "params.model_path: cannot be set through the web API" in r.json()["detail"]
    r = clients["res"].post("/api/jobs", json={"kind": "lora-vlm", "params": {"project": "toy", "model": "../x"}})
    assert r.status_code == 422 and "must be a plain name" in r.json()["detail"]
    for params, expect in (({"rank": 0}, "params.rank: must be at least 1, got 0"),
                           ({"lora": {"vision_rank": -1}}, "params.vision_rank: must be at least 1, got -1"),
                           ({"lora": {"model_path": "/etc"}}, "params.lora: unknown trainer parameter(s)")):
        r = clients["res"].post("/api/jobs", json={"kind": "lora-vlm", "params": {"project": "toy", **params}})
        assert r.status_code == 422 and expect in r.json()["detail"], r.text
    r = clients["res"].post("/api/jobs", json={"kind": "train-cnn", "params": {"project": "toy"}, "max_attempts": 0})
    assert r.status_code == 422 and "max_attempts" in r.json()["detail"]
    r = clients["res"].post("/api/jobs", json={"kind": "train-resnet18",
                                               "params": {"project": "toy", "pretrained_weights": "imagenet.pth"}})
    assert r.status_code == 422 and "params.pretrained_weights: no file 'imagenet.pth'" in r.json()["detail"]
    assert clients["res"].get("/api/jobs/999").status_code == 404
    assert clients["res"].get("/api/jobs/../etc").status_code == 404
    assert clients["res"].get("/api/artifacts/art-0123456789abcdef").status_code == 404
    assert clients["res"].get("/api/artifacts/..%2F..%2Fdasip.db/download").status_code == 404


def test_cancel_rights_and_finished_jobs(clients, finished_job) -> None:
    job = clients["res"].post("/api/jobs", json={"kind": "train-cnn", "params": {"project": "toy"}}).json()
    r = clients["res2"].post(f"/api/jobs/{job['id']}/cancel")
    assert r.status_code == 403 and "only its owner or an admin" in r.json()["detail"]
    r = clients["res"].post(f"/api/jobs/{job['id']}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    r = clients["res"].post(f"/api/jobs/{job['id']}/cancel")
    assert r.status_code == 409 and "already cancelled" in r.json()["detail"]
    other = clients["res"].post("/api/jobs", json={"kind": "train-cnn", "params": {"project": "toy"}}).json()
    assert clients["admin"].post(f"/api/jobs/{other['id']}/cancel").json()["status"] == "cancelled"
    listed = clients["res"].get("/api/jobs?status=cancelled").json()
    assert [j["id"] for j in listed] == [other["id"], job["id"]]
    assert [j["id"] for j in clients["res2"].get("/api/jobs?mine=true").json()] == []
    r = clients["res"].post(f"/api/jobs/{finished_job['id']}/cancel")
    assert r.status_code == 409 and "already succeeded" in r.json()["detail"]
    assert clients["res"].get("/api/jobs?status=weird").status_code == 422


def test_the_live_log_pages_by_line_id(clients, finished_job) -> None:
    job_id = finished_job["id"]
    full = clients["res"].get(f"/api/jobs/{job_id}").json()
    assert full["log"] and full["log_next"] == full["log"][-1]["id"]
    first = clients["res"].get(f"/api/jobs/{job_id}?log_limit=2").json()
    rest = clients["res"].get(f"/api/jobs/{job_id}?log_after={first['log_next']}").json()
    assert [x["id"] for x in first["log"] + rest["log"]] == [x["id"] for x in full["log"]]
    assert clients["res"].get(f"/api/jobs/{job_id}?log_after={full['log_next']}").json()["log"] == []


def test_registry_lists_reads_and_downloads_artifacts(clients, finished_job) -> None:
    [art_id] = finished_job["artifacts"]
    listed = clients["res"].get("/api/artifacts?project=toy").json()
    assert [a["id"] for a in listed] == [art_id]
    assert listed[0]["snapshot_id"] == finished_job["snapshot_id"] and listed[0]["job_id"] == finished_job["id"]
    assert listed[0]["metrics"]["accuracy"] is not None
    assert listed[0]["env"] == "toy"  # the task of the snapshot's episodes, kept in the manifest and the row
    assert clients["res"].get(f"/api/artifacts?snapshot={finished_job['snapshot_id']}").json()[0]["id"] == art_id
    assert clients["res"].get("/api/artifacts?kind=lora-vlm").json() == []
    detail = clients["res"].get(f"/api/artifacts/{art_id}").json()
    assert detail["damaged"] is False and detail["kind"] == "cnn"
    assert detail["mapping"]["C"] == "100:heun:sde:tweedie"  # the paper's preset
    assert detail["metrics_full"]["test"]["n"] == detail["metrics"]["n"]
    png = clients["res"].get(f"/api/artifacts/{art_id}/confusion.png")
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    r = clients["res"].get(f"/api/artifacts/{art_id}/download")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    names = zipfile.ZipFile(io.BytesIO(r.content)).namelist()
    assert f"{art_id}/manifest.json" in names and f"{art_id}/model.safetensors" in names


def test_export_model_to_a_zip_and_a_folder(finished_job, settings) -> None:
    import app.cli.commands_jobs  # noqa: F401
    from app.cli.groups import root
    from app.core.config import reset_settings_cache
    from classifiers.artifact import load_artifact

    [art_id] = finished_job["artifacts"]
    env = {"DASIP_DATA_DIR": str(settings.data_dir), "DASIP_DATABASE_URL": settings.database_url}
    runner = CliRunner()
    reset_settings_cache()
    try:
        z = settings.data_dir.parent / "m.zip"
        res = runner.invoke(root, ["export", "model", art_id, "--out", str(z)], env=env)
        assert res.exit_code == 0, res.output
        assert f"{art_id}/manifest.json" in zipfile.ZipFile(z).namelist()
        folder = settings.data_dir.parent / "m-folder"
        res = runner.invoke(root, ["export", "model", art_id, "--out", str(folder)], env=env)
        assert res.exit_code == 0, res.output
        assert load_artifact(folder).classes == json.loads((folder / "manifest.json").read_text())["classes"]
        res = runner.invoke(root, ["export", "model", art_id, "--out", str(folder)], env=env)
        assert "already exists" in str(res.exception)
    finally:
        reset_settings_cache()


def test_train_inline_runs_in_the_foreground(db, settings) -> None:
    import app.cli.commands_jobs  # noqa: F401
    from app.cli.groups import root
    from app.core.config import reset_settings_cache

    env = {"DASIP_DATA_DIR": str(settings.data_dir), "DASIP_DATABASE_URL": settings.database_url,
           "DASIP_QUEUE_URL": settings.queue_url}
    reset_settings_cache()
    try:
        # --params in the older form, the trainer's other parameters in one `train` object: still taken
        res = CliRunner().invoke(root, ["train", "resnet18", "--project", "toy", "--inline", "-p", "epochs=1",
                                        "-p", "image_size=32", "--params", json.dumps({"train": {"latency_runs": 3}})],
                                 env=env)
    finally:
        reset_settings_cache()
    assert res.exit_code == 0, res.output
    job = service.list_jobs(db, limit=1)[0]
    assert job["kind"] == "train-resnet18" and job["worker_id"].startswith("inline:")
    assert job["status"] == "succeeded" and job["owner"] is None and len(job["artifacts"]) == 1
    from classifiers.artifact import read_manifest

    assert read_manifest(settings.artifacts_dir / job["artifacts"][0]).kind == "resnet18"
    assert f"job {job['id']} succeeded: artifact {job['artifacts'][0]}" in res.output


def test_pages(app, clients, finished_job) -> None:
    res = clients["res"]
    for path in ("/jobs", f"/jobs/{finished_job['id']}", "/artifacts", f"/artifacts/{finished_job['artifacts'][0]}"):
        r = res.get(path)
        assert r.status_code == 200 and "text/html" in r.headers["content-type"], path
        assert 'href="/jobs"' in r.text and 'href="/artifacts"' in r.text  # the nav links
    assert res.get("/jobs/424242").status_code == 404
    assert res.get("/artifacts/art-0000000000000000").status_code == 404
    assert clients["ann"].get("/jobs").status_code == 403
    anon = client_for(app)
    r = anon.get("/jobs", follow_redirects=False, headers={"accept": "text/html"})
    assert r.status_code == 303 and r.headers["location"].startswith("/login")


def test_serve_runs_a_reaper_and_an_embedded_worker_process(clients, db, settings) -> None:
    """What `dasip serve` runs beside uvicorn (app.jobs.worker.serve_jobs): the worker is a child process."""
    import os

    from app.jobs.worker import serve_jobs
    from tests.support.jobs import wait_for

    with serve_jobs(settings) as proc:
        assert proc is not None and proc.pid != os.getpid()
        wait_for(lambda: any(w["pid"] == proc.pid and w["alive"] for w in service.workers(db, settings)), 120,
                 what="the embedded worker to register")
        r = clients["res"].post("/api/jobs", json={"kind": "train-cnn", "params": {"project": "toy", **FAST}})
        job = wait_finished(db, r.json()["id"])
        assert job["status"] == "succeeded" and job["worker_id"].split(":")[1] == str(proc.pid)
    assert proc.poll() is not None  # stopped with the server
    assert all(w["pid"] != proc.pid for w in service.workers(db, settings))


def test_a_damaged_artifact_is_reported_not_served(clients, finished_job, settings) -> None:
    """Last in this module: it damages the shared artifact."""
    from app.cli.groups import CliError, root

    [art_id] = finished_job["artifacts"]
    weights = settings.artifacts_dir / art_id / "model.safetensors"
    blob = bytearray(weights.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    weights.write_bytes(bytes(blob))
    detail = clients["res"].get(f"/api/artifacts/{art_id}").json()
    assert detail["damaged"] is True
    assert detail["error"] == f"artifact {art_id}: file 'model.safetensors' is damaged (sha256 does not match the manifest)"
    r = clients["res"].get(f"/api/artifacts/{art_id}/download")
    assert r.status_code == 409 and "model.safetensors' is damaged" in r.json()["detail"]
    import app.cli.commands_jobs  # noqa: F401  (attaches `export model`)

    out = settings.data_dir.parent / "exported.zip"
    result = CliRunner().invoke(root, ["export", "model", art_id, "--out", str(out)],
                                env={"DASIP_DATA_DIR": str(settings.data_dir),
                                     "DASIP_DATABASE_URL": settings.database_url})
    assert isinstance(result.exception, CliError)
    assert "model.safetensors' is damaged" in str(result.exception)
    assert not out.exists() and not list(out.parent.glob(".exported.zip*"))
