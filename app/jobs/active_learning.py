"""Active learning: retrain a project's CNN every N new consensus labels and refresh its suggestions.

A small state machine on the project's suggester row, advanced by `tick` (the reaper calls it every round, so a
running studio notices new labels within a heartbeat; a researcher's "retrain now" calls `start_retrain`):

1. due (at least `retrain_every` consensus labels since the last retrain, none running): freeze a snapshot and
   submit the ordinary ``train-cnn`` job on it (with the project's ``committee``: that many CNNs, whose
   disagreement the disagreement order reads); the row keeps the job id and the label count it started from;
2. that job succeeded: its artifact becomes the project's suggester and a ``suggest`` job computes every
   frame's suggestion, uncertainty and committee disagreement from it (the active-learning orders read those);
3. it failed or was cancelled: the row says so and the next retrain waits for N more labels.
"""

from __future__ import annotations

import logging
from typing import Any

from sqlmodel import select

from app.core.config import Settings
from app.core.db import Database
from app.jobs.submit import submit_job
from app.models import Artifact, Job, JobStatus, Project, Suggester
from app.models.job import FINISHED as FINISHED_JOB_STATUSES
from app.services import suggestions as suggestion_service
from app.services.errors import Conflict, ServiceError
from app.services.projects import get_project

log = logging.getLogger(__name__)


def start_retrain(db: Database, settings: Settings, project_name: str, *, owner_id: int | None,
                  due_at: int | None = None) -> int | None:
    """Submit the train-cnn job of a retrain (snapshot taken now); returns its id, or None when another caller
    claimed this retrain first. `due_at` None: a researcher asked (no due check). A refused submission (too few
    labels, ...) is recorded on the suggester row and raised."""
    with db.read() as session:
        project = get_project(session, project_name)
        row = suggestion_service.get_suggester(session, project)
        running = session.get(Job, row.retrain_job_id) if row.retrain_job_id else None
    if running is not None and running.status not in FINISHED_JOB_STATUSES:
        raise Conflict(f"project {project.name!r} is retraining already (job {running.id})")
    if not suggestion_service.claim_retrain(db, int(project.id), due_at):
        return None
    # latency_runs: a retrain every N labels need not time 200 single-frame calls each time
    params = {"project": project.name, "epochs": row.retrain_epochs, "patience": 10, "labels": "soft", "seed": 0,
              "mapping": suggestion_service.retrain_mapping(project), "latency_runs": 20, "committee": row.committee}
    try:
        job_id = submit_job(db, settings, "train-cnn", params, owner_id=owner_id, via="cli")
    except ServiceError as exc:
        suggestion_service.set_state(db, int(project.id), message=f"retrain not started: {exc.message}")
        raise
    suggestion_service.set_state(db, int(project.id), retrain_job_id=job_id,
                                 message=f"retraining the CNN (job {job_id})")
    return job_id


def refresh(db: Database, settings: Settings, project_name: str, *, owner_id: int | None) -> int:
    """Submit the suggest job for the project's suggester artifact; returns the job id."""
    with db.read() as session:
        project = get_project(session, project_name)  # an unknown project is a 404 before any job is made
    job_id = submit_job(db, settings, "suggest", {"project": project_name}, owner_id=owner_id, via="cli")
    suggestion_service.set_state(db, int(project.id), suggest_job_id=job_id)
    return job_id


def _advance(db: Database, settings: Settings, project: Project, row: Suggester) -> str | None:
    """One step of the state machine for one project; returns what it did (for the log), or None."""
    if row.retrain_job_id is not None:
        with db.read() as session:
            job = session.get(Job, row.retrain_job_id)
            art = session.exec(select(Artifact.id).where(Artifact.job_id == row.retrain_job_id)).first()
        if job is not None and job.status not in FINISHED_JOB_STATUSES:
            return None
        if job is None or job.status != JobStatus.succeeded.value or art is None:
            why = "gone" if job is None else (job.error or job.status)
            suggestion_service.set_state(db, int(project.id), retrain_job_id=None,
                                         message=f"retrain job {row.retrain_job_id} did not succeed: {why}")
            return f"retrain job {row.retrain_job_id} of {project.name} ended without an artifact"
        suggestion_service.set_state(db, int(project.id), retrain_job_id=None, artifact_id=art,
                                     message=f"retrained: {art} suggests now")
        job_id = refresh(db, settings, project.name, owner_id=job.owner_id)
        return f"{project.name}: {art} attached, suggestions job {job_id}"
    with db.read() as session:
        due = suggestion_service.retrain_due(session, project)
    if due is None:
        return None
    job_id = start_retrain(db, settings, project.name, owner_id=None, due_at=due)
    return None if job_id is None else f"{project.name}: {due} consensus labels, retrain job {job_id}"


def tick(db: Database, settings: Settings, project_name: str | None = None) -> list[str]:
    """Advance every project with active learning on (or one project); returns what was done. A project whose
    step fails is logged and skipped, so one bad project never stops the others."""
    with db.read() as session:
        q = select(Project, Suggester).join(Suggester, Suggester.project_id == Project.id).where(
            (Suggester.retrain_every.is_not(None)) | (Suggester.retrain_job_id.is_not(None)))  # type: ignore[union-attr]
        if project_name is not None:
            q = q.where(Project.name == project_name)
        pairs = list(session.exec(q).all())
    done: list[str] = []
    for project, row in pairs:
        try:
            note = _advance(db, settings, project, row)
        except ServiceError as exc:
            log.warning("active learning, project %s: %s", project.name, exc.message)
            continue
        if note:
            log.info("active learning: %s", note)
            done.append(note)
    return done


def status(db: Database, project_name: str) -> dict[str, Any]:
    with db.read() as session:
        return suggestion_service.suggester_dict(session, get_project(session, project_name))
