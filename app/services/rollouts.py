"""Outputs of rollout and calibrate jobs: ``<data dir>/rollouts/<job id>/``, read by the result page and its API.

A job writes everything into its attempt's work folder (``out/``), then renames that folder here as its last
step. The page shows it only while the job row is ``succeeded`` (a folder of a job that did not succeed is
never shown), and everything in it is named by the job id plus a whitelisted file name or a position in
``view.json`` (videos, plots): a request never carries a path.

    rollouts/<job id>/
      view.json                       what the page needs (summary, config, seeds, tables, videos, plots)
      result.json, result.csv, result.episodes.csv     (rollout) the full result, its mode and episode CSVs
      calibration.json                (calibrate) the evidence
      plots/*.png, videos/*.mp4
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from app.core.config import Settings
from app.core.db import Database
from app.core.files import move_folder
from app.models import Job, JobStatus
from app.services.errors import Conflict, NotFound

KINDS = ("rollout", "calibrate")
DOWNLOADS = {
    "result.json": "application/json",
    "result.csv": "text/csv",
    "result.episodes.csv": "text/csv",
    "calibration.json": "application/json",
}
VIEW = "view.json"


def rollouts_dir(settings: Settings) -> Path:
    return settings.data_dir / "rollouts"


def publish(settings: Settings, folder: Path, job_id: int) -> Path:
    """Rename a finished output folder to rollouts/<job id> (an earlier attempt's folder is replaced)."""
    root = rollouts_dir(settings)
    root.mkdir(parents=True, exist_ok=True)
    dest = root / str(job_id)
    old = None
    if dest.exists():
        old = root / f".{job_id}.old-{os.getpid()}"
        dest.rename(old)
    move_folder(folder, dest)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return dest


def _job(db: Database, job_id: int) -> Job:
    with db.read() as session:
        job = session.get(Job, job_id)
    if job is None or job.kind not in KINDS:
        raise NotFound(f"no rollout or calibration job {job_id}")
    return job


def result_folder(db: Database, settings: Settings, job_id: int) -> Path:
    """The output folder of a succeeded rollout/calibrate job (409 while it has not succeeded)."""
    job = _job(db, job_id)
    if job.status != JobStatus.succeeded.value:
        raise Conflict(f"job {job_id} is {job.status}: its results appear when it has succeeded")
    folder = rollouts_dir(settings) / str(job_id)
    if not (folder / VIEW).is_file():
        raise NotFound(f"job {job_id}: its output folder is missing from the data dir's rollouts/")
    return folder


def view(db: Database, settings: Settings, job_id: int) -> dict[str, Any]:
    folder = result_folder(db, settings, job_id)
    data = json.loads((folder / VIEW).read_text())
    data["job_id"] = job_id
    return data


def download(db: Database, settings: Settings, job_id: int, name: str) -> tuple[Path, str]:
    if name not in DOWNLOADS:
        raise NotFound(f"no file {name!r} (files: {', '.join(DOWNLOADS)})")
    path = result_folder(db, settings, job_id) / name
    if not path.is_file():
        raise NotFound(f"job {job_id} has no {name}")
    return path, DOWNLOADS[name]


def _listed(db: Database, settings: Settings, job_id: int, what: str, index: int) -> Path:
    folder = result_folder(db, settings, job_id)
    items = json.loads((folder / VIEW).read_text()).get(what) or []
    if not 0 <= index < len(items):
        raise NotFound(f"job {job_id} has no {what[:-1]} {index}")
    rel = Path(items[index]["file"])
    path = (folder / rel).resolve()
    if folder.resolve() not in path.parents or not path.is_file():
        raise NotFound(f"job {job_id}: {what[:-1]} {index} is missing")
    return path


def video(db: Database, settings: Settings, job_id: int, index: int) -> Path:
    return _listed(db, settings, job_id, "videos", index)


def plot(db: Database, settings: Settings, job_id: int, index: int) -> Path:
    return _listed(db, settings, job_id, "plots", index)
