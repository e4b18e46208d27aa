"""Results of rollout and calibrate jobs (researchers): the page's data, downloads, plots and videos by id."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Query
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict

from app.api.deps import MAX_ID, DbDep, PlainInt, ResearcherUser, SettingsDep
from app.jobs import service as job_service
from app.jobs.kinds import get_kind
from app.jobs.kinds.rollout import RolloutJob, planned_rollout
from app.jobs.registry import SubmitContext, check_params
from app.schemas.common import errors, file_response
from app.schemas.jobs import JobPublic
from app.schemas.rollouts import RolloutDefaults, RolloutEstimate, RolloutView
from app.services import rollout_plan as plan_service
from app.services import rollouts as rollout_service

# Every route: researchers only (401, 403); a job's files: 404 when not there, 409 until the job has succeeded.
router = APIRouter(prefix="/api/rollouts", tags=["rollouts"], responses=errors(401, 403))
_AS_IS = {"response_model_exclude_unset": True}  # the services' dicts go out with exactly their keys

JobId = Annotated[int, Path(ge=1, le=MAX_ID, description="job id of a rollout or calibrate job"), PlainInt]
PlotIndex = Annotated[int, Path(ge=0, le=10000), PlainInt]
VideoIndex = Annotated[int, Path(ge=0, le=100000), PlainInt]
_PRIVATE = {"Cache-Control": "private, max-age=3600"}


@router.get("", response_model=list[JobPublic], responses=errors(422), **_AS_IS)
def list_rollouts(_user: ResearcherUser, db: DbDep,
                  limit: Annotated[int, Query(ge=1, le=500), PlainInt] = 100) -> list[dict]:
    """Rollout, calibrate and policy-train jobs, newest first (their status, progress and compact result)."""
    out: list[dict] = []
    for kind in ("rollout", "calibrate", "policy-train"):
        out += job_service.list_jobs(db, kind=kind, limit=limit)
    out.sort(key=lambda j: j["id"], reverse=True)
    return out[:limit]


class EstimateRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    params: dict[str, Any] = {}


@router.get("/defaults", response_model=RolloutDefaults, responses=errors(404, 422))
def rollout_defaults(_user: ResearcherUser, db: DbDep, settings: SettingsDep,
                     policy: Annotated[str | None, Query(max_length=200)] = None) -> dict:
    """The Rollouts form's starting values for a checkpoint (default: repo-pusht_lowdim_v2): episodes, modes,
    the classifier pre-selected (never one at or below its majority baseline: those are in `flagged`) and the
    calibrated mapping for the pair when there is one."""
    return plan_service.defaults(db, settings, policy or None)


@router.post("/estimate", response_model=RolloutEstimate, responses=errors(422))
def rollout_estimate(body: EstimateRequest, user: ResearcherUser, db: DbDep, settings: SettingsDep) -> dict:
    """How long a rollout with these params (those of `POST /api/jobs` kind `rollout`) would take, mode by mode,
    with the source of every cost; the same checks (and 422s) as a submission, and nothing is started."""
    params = check_params(get_kind("rollout"), body.params, "api")
    assert isinstance(params, RolloutJob)
    ctx = SubmitContext(db=db, settings=settings, user_id=user.id, via="api")
    return plan_service.estimate(db, settings, planned_rollout(params, ctx))


@router.get("/{job_id}", response_model=RolloutView, responses=errors(404, 409), **_AS_IS)
def get_rollout(_user: ResearcherUser, db: DbDep, settings: SettingsDep, job_id: JobId) -> dict:
    """Summary per mode, tables, config, seeds, code version, plots and videos (by position); 409 until the job
    has succeeded."""
    return rollout_service.view(db, settings, job_id)


@router.get("/{job_id}/files/{name}", response_class=FileResponse, responses={
    **file_response(*sorted(set(rollout_service.DOWNLOADS.values())), description="the file"), **errors(404, 409)})
def download(_user: ResearcherUser, db: DbDep, settings: SettingsDep, name: str, job_id: JobId) -> FileResponse:
    """result.json, result.csv, result.episodes.csv (rollout) or calibration.json (calibrate)."""
    path, media = rollout_service.download(db, settings, job_id, name)
    return FileResponse(path, media_type=media, filename=f"job{job_id}-{name}")


@router.get("/{job_id}/plots/{index}.png", response_class=FileResponse,
            responses={**file_response("image/png", description="the plot"), **errors(404, 409)})
def plot(_user: ResearcherUser, db: DbDep, settings: SettingsDep, job_id: JobId, index: PlotIndex) -> FileResponse:
    """A plot listed in the result's `plots` (the success-vs-compute scatter, compute per step by label)."""
    return FileResponse(rollout_service.plot(db, settings, job_id, index), media_type="image/png", headers=_PRIVATE)


@router.get("/{job_id}/videos/{index}.mp4", response_class=FileResponse,
            responses={**file_response("video/mp4", description="the video"), **errors(404, 409)})
def video(_user: ResearcherUser, db: DbDep, settings: SettingsDep, job_id: JobId, index: VideoIndex) -> FileResponse:
    """An episode video listed in the result's `videos` (label, confidence, triple and NFE drawn on every frame)."""
    return FileResponse(rollout_service.video(db, settings, job_id, index), media_type="video/mp4",
                        headers=_PRIVATE)
