"""Background jobs (researchers): start one, list them, follow one (progress + log), cancel (owner or admin)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from pydantic import BaseModel, ConfigDict, Field

from app.api.deps import MAX_ID, DbDep, JobId, PlainInt, ResearcherUser, SettingsDep
from app.jobs import service as job_service
from app.jobs.kinds import all_kinds, get_kind
from app.jobs.submit import MAX_ATTEMPTS_LIMIT, submit_job
from app.schemas.common import errors
from app.schemas.jobs import JobDetail, JobKindPublic, JobPublic, WorkerPublic
from app.services.errors import Forbidden

# Every route: researchers only (401, 403).
router = APIRouter(prefix="/api/jobs", tags=["jobs"], responses=errors(401, 403))
_AS_IS = {"response_model_exclude_unset": True}  # the services' dicts go out with exactly their keys


class NewJob(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: str = Field(max_length=64)
    params: dict[str, Any] = {}
    max_attempts: int | None = Field(None, ge=1, le=MAX_ATTEMPTS_LIMIT)  # default DASIP_JOB_MAX_ATTEMPTS


@router.get("/kinds", response_model=list[JobKindPublic], **_AS_IS)
def kinds(_user: ResearcherUser) -> list[dict]:
    """The job kinds and their parameters (what the new-job form shows)."""
    return [k.describe() for k in all_kinds()]


@router.get("/workers", response_model=list[WorkerPublic], **_AS_IS)
def workers(_user: ResearcherUser, db: DbDep, settings: SettingsDep) -> list[dict]:
    """Workers that have not stopped: queues, GPUs, heartbeat, running jobs."""
    return job_service.workers(db, settings)


@router.get("", response_model=list[JobPublic], responses=errors(404, 422), **_AS_IS)
def list_jobs(
    _user: ResearcherUser, db: DbDep, status: str | None = None, kind: str | None = None,
    project: str | None = None, mine: bool = False, limit: Annotated[int, Query(ge=1, le=500), PlainInt] = 50,
    before: Annotated[int | None, Query(ge=1, le=MAX_ID, description="only jobs with a smaller id"), PlainInt] = None,
    parent: Annotated[int | None, Query(ge=1, le=MAX_ID, description="the shards of this job"), PlainInt] = None,
) -> list[dict]:
    """Newest first; `before=<id>` pages back. Shards of a sharded run are listed only with `parent=<id>`."""
    return job_service.list_jobs(db, status=status, kind=kind, project=project,
                                 owner_id=_user.id if mine else None, limit=limit, before=before, parent=parent)


@router.post("", status_code=201, response_model=JobDetail, responses=errors(404, 409, 413, 422, 503), **_AS_IS)
def create_job(body: NewJob, user: ResearcherUser, db: DbDep, settings: SettingsDep) -> dict:
    """Check the params and queue the job; 422 names the bad parameter, 503 when the queue is unreachable."""
    kind = get_kind(body.kind)
    if not user.has_role(kind.role):
        raise Forbidden(f"starting a {kind.name} job needs the {kind.role.value} role")
    job_id = submit_job(db, settings, body.kind, body.params, owner_id=user.id, via="api",
                        max_attempts=body.max_attempts)
    return job_service.get_job(db, job_id)


@router.get("/{job_id}", response_model=JobDetail, responses=errors(404, 422), **_AS_IS)
def get_job(
    _user: ResearcherUser, db: DbDep, job_id: JobId,
    log_after: Annotated[int, Query(ge=0, le=MAX_ID, description="log line id to start after"), PlainInt] = 0,
    log_limit: Annotated[int, Query(ge=1, le=2000), PlainInt] = 500,
) -> dict:
    """The job with its log lines after id `log_after` (poll with the last `log_next` for a live log)."""
    return job_service.get_job(db, job_id, log_after=log_after, log_limit=log_limit)


@router.post("/{job_id}/cancel", response_model=JobPublic, responses=errors(404, 409), **_AS_IS)
def cancel_job(user: ResearcherUser, db: DbDep, job_id: JobId) -> dict:
    """A queued job is cancelled at once; a running one stops at its next check (within seconds)."""
    job_service.cancel_job(db, job_id, user.id, user.role)
    return job_service.get_job(db, job_id, log_after=None)
