"""Uploads imported in the background: the `import` job kind, its checks before the job, requeue, the sweep."""

from __future__ import annotations

import os
import shutil
import time

import pytest

from app.jobs.submit import submit_job
from tests.support.app import client_for
from tests.support.jobs import log_text, wait_finished, wait_job_dir_removed
from tests.support.uploads import stored_state, zip_folder, zip_members


def _upload(client, project: str, name: str, data: bytes, **form: str):  # type: ignore[no-untyped-def]
    return client.post(f"/api/projects/{project}/imports", files={"file": (name, data)},
                       data={"background": "true", "every": "4", "adaptive": "false", **form})


def _uploads(settings) -> list[str]:  # type: ignore[no-untyped-def]
    return sorted(p.name for p in settings.uploads_dir.iterdir()) if settings.uploads_dir.is_dir() else []


def test_a_background_upload_is_imported_by_a_job(app, db, settings, researcher, worker, toy_store) -> None:
    from app.services.projects import create_project

    create_project(db, "bg")
    client = client_for(app, researcher)
    r = _upload(client, "bg", "toy-store.zip", zip_folder(toy_store))
    assert r.status_code == 202, r.text
    job = r.json()["job"]
    assert job["kind"] == "import" and job["status"] == "queued" and r.json()["url"] == f"/jobs/{job['id']}"
    assert job["project"] == "bg" and job["params"]["filename"] == "toy-store.zip"
    assert _uploads(settings) == [f"up-{job['params']['upload']}"]  # saved, waiting for a worker
    assert client.get("/api/projects/bg/imports").json() == []
    worker()
    done = wait_finished(db, job["id"])
    assert done["status"] == "succeeded", done["error"]
    res = done["result"]
    assert (res["project"], res["name"], res["source_format"], res["episodes"], res["file"]) == (
        "bg", "toy-store", "dp-zarr", 4, "toy-store.zip")
    assert res["frames"] == 4 * 11  # steps 0, 4, ..., 36 and the last (39) of each 40-step episode
    listed = client.get("/api/projects/bg/imports").json()
    assert [(d["id"], d["frames"]) for d in listed] == [(res["dataset_id"], res["frames"])]
    wait_job_dir_removed(settings, job["id"])  # with the upload moved into it
    assert _uploads(settings) == []
    text = log_text(db, job["id"])
    assert "storing 44 frames" in text and "writing 4 episodes and 44 frames to the database" in text
    assert str(settings.data_dir) not in text  # the log names the sender's file, never the server's path


def test_bad_uploads_are_refused_before_any_job(app, db, settings, researcher) -> None:
    from app.services.projects import create_project

    create_project(db, "bg")
    client = client_for(app, researcher)
    before = stored_state(db, settings)
    cases = [
        ("bg", "notes.txt", b"hello", {}, 415, "unsupported file type"),
        ("bg", "empty.zip", b"", {}, 400, "the file is empty"),
        ("bg", "fake.zip", b"not a zip at all", {}, 400, "not a readable zip file"),
        ("bg", "evil.zip", zip_members({"../escape.png": b"x"}), {}, 400, "unsafe path"),
        ("nope", "data.zip", zip_members({"a.png": b"x"}), {}, 404, "nope"),
        ("bg", "data.zip", zip_members({"a.png": b"x"}), {"every": "0"}, 422, "every"),
    ]
    for project, name, data, form, status, words in cases:
        r = _upload(client, project, name, data, **form)
        assert r.status_code == status, (name, r.status_code, r.text)
        assert words.lower() in r.json()["detail"].lower(), (name, r.text)
        assert str(settings.data_dir) not in r.text
    assert client.get("/api/jobs").json() == [] and _uploads(settings) == [] and stored_state(db, settings) == before
    # The kind is the upload route's alone: the jobs API refuses it, and the new-job form does not offer it.
    r = client.post("/api/jobs", json={"kind": "import", "params": {}})
    assert r.status_code == 422 and "upload" in r.json()["detail"]
    r = client.post("/api/jobs", json={"kind": "import", "params": {"upload": "0" * 32, "project": "bg"}})
    assert r.status_code == 422 and "cannot be set through the web API" in r.json()["detail"]
    kinds = {k["kind"]: k for k in client.get("/api/jobs/kinds").json()}
    assert kinds["import"]["form"] is False and kinds["train-cnn"]["form"] is True


def test_a_failed_background_import_stores_nothing(app, db, settings, researcher, worker) -> None:
    client = client_for(app, researcher)
    before = stored_state(db, settings)
    # A readable zip of no dataset, for a project the import would create: the job fails, nothing is left.
    r = _upload(client, "fresh", "notes.zip", zip_members({"readme.txt": b"not a dataset"}), create="true")
    assert r.status_code == 202, r.text
    worker()
    done = wait_finished(db, r.json()["job"]["id"])
    assert done["status"] == "failed"
    assert "notes" in done["error"] and str(settings.data_dir) not in done["error"]
    assert client.get("/api/projects/fresh").status_code == 404
    wait_job_dir_removed(settings, done["id"])
    assert stored_state(db, settings) == before and _uploads(settings) == []


def test_a_requeued_import_finds_its_upload_in_the_checkpoint_folder(app, db, settings, researcher, worker,
                                                                     toy_store) -> None:
    """What a first attempt that died after taking the upload leaves: the upload in the job's checkpoint folder
    (and maybe a half-unpacked archive); the next attempt imports it once."""
    from app.services.projects import create_project

    create_project(db, "bg")
    client = client_for(app, researcher)
    job = _upload(client, "bg", "toy-store.zip", zip_folder(toy_store)).json()["job"]
    checkpoint = settings.jobs_dir / str(job["id"]) / "checkpoint"
    checkpoint.mkdir(parents=True)
    shutil.move(str(settings.uploads_dir / f"up-{job['params']['upload']}"), str(checkpoint / "upload"))
    (checkpoint / "upload" / "unpacked" / "left-over").mkdir(parents=True)
    worker()
    done = wait_finished(db, job["id"])
    assert done["status"] == "succeeded", done["error"]
    assert [d["episodes"] for d in client.get("/api/projects/bg/imports").json()] == [4]


def test_cancelled_before_it_ran_its_upload_is_swept(app, db, settings, researcher) -> None:
    from app.jobs.worker import Reaper
    from app.services.projects import create_project

    create_project(db, "bg")
    client = client_for(app, researcher)
    first = _upload(client, "bg", "a.zip", zip_members({"a/0.png": b"x"})).json()["job"]
    second = _upload(client, "bg", "b.zip", zip_members({"b/0.png": b"x"})).json()["job"]
    assert client.post(f"/api/jobs/{first['id']}/cancel").json()["status"] == "cancelled"
    folders = {j["id"]: settings.uploads_dir / f"up-{j['params']['upload']}" for j in (first, second)}
    reaper = Reaper(settings)
    assert reaper.sweep_uploads() == []  # a day must pass: an upload may still be on its way to a job
    day_ago = time.time() - 25 * 3600
    for folder in folders.values():
        os.utime(folder, (day_ago, day_ago))
    assert reaper.sweep_uploads() == [folders[first["id"]].name]  # the queued job keeps its upload
    assert not folders[first["id"]].exists() and folders[second["id"]].is_dir()


@pytest.mark.parametrize("token", ["../../etc", "up-" + "0" * 32, "0" * 31, "G" * 32])
def test_upload_tokens_are_never_paths(settings, token: str) -> None:
    from app.services.errors import Invalid
    from app.services.imports import upload_folder

    with pytest.raises(Invalid, match="not an upload id"):
        upload_folder(settings, token)
    assert upload_folder(settings, "0" * 32) == settings.uploads_dir / f"up-{'0' * 32}"


def test_service_submit_checks_the_upload_token(db, settings) -> None:
    from app.services.errors import Invalid

    with pytest.raises(Invalid, match="not an upload id"):
        submit_job(db, settings, "import", {"project": "bg", "upload": "../x", "filename": "x.zip",
                                            "suffix": ".zip"}, owner_id=None, via="upload")
