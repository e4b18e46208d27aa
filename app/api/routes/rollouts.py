"""Results of rollout and calibrate jobs (researchers): the page's data, downloads, plots and videos by id."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query
from fastapi.responses import FileResponse

from app.api.deps import MAX_ID, DbDep, PlainInt, ResearcherUser, SettingsDep
from app.jobs import service as job_service
from app.schemas.common import errors, file_response
from app.schemas.jobs import JobPublic
from app.schemas.rollouts import RolloutView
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
