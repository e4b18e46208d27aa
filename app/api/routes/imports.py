"""Imports for researchers: upload a dataset file (any format of the episode store's importers).

The upload's sender (login, CSRF, researcher role) and its size are checked by `app.api.limits.BodyLimits`
before FastAPI reads the form: a refused upload is never spooled to disk.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from typing import Annotated

from fastapi import APIRouter, Depends, File, Form, UploadFile
from fastapi.responses import JSONResponse

from app.api.deps import DbDep, ProjectName, ResearcherUser, SettingsDep
from app.jobs import service as job_service
from app.jobs.submit import submit_job
from app.schemas.common import errors
from app.schemas.imports import DatasetPublic, ImportPublic, ImportQueued
from app.services import imports as import_service
from app.services.projects import get_project

# Every route: researchers only (401, 403); 404 for a project that is not there.
router = APIRouter(prefix="/api/projects", tags=["imports"], responses=errors(401, 403, 404))


@dataclass(frozen=True)
class ImportTarget:
    project: str
    create: bool


def import_target(
    project: ProjectName,
    db: DbDep,
    create: bool = Form(False, description="create the project (default label set, k = 3) if it does not exist"),
) -> ImportTarget:
    # Checked before the rest of the form is validated, so an unknown project is 404 whatever the body holds.
    # With create=true a missing project is made inside the import's transaction (none is left if it fails).
    if not create:
        with db.read() as session:
            get_project(session, project)
    return ImportTarget(project, create)


Target = Annotated[ImportTarget, Depends(import_target)]


@router.get("/{project}/imports", response_model=list[DatasetPublic])
def list_imports(project: ProjectName, _user: ResearcherUser, db: DbDep) -> list[dict]:
    return import_service.list_datasets(db, project)


@router.post("/{project}/imports", status_code=201, response_model=ImportPublic, responses={
    202: {"model": ImportQueued, "description": "with background=true: the import job, queued"},
    **errors(400, 409, 413, 415, 422, 503)})
def upload(
    user: ResearcherUser,
    target: Target,
    db: DbDep,
    settings: SettingsDep,
    file: UploadFile = File(..., description=".zip (zarr / LeRobot / image folder), .hdf5 (robomimic) or a video"),
    every: int = Form(5, ge=1, le=100000, description="take every n-th step as a frame to label"),
    adaptive: bool = Form(True),
    background: bool = Form(False, description="import in an `import` job: answer 202 with the job at once"),
) -> dict | JSONResponse:
    """Import an uploaded file: its episodes, and frames picked every `every` steps (+ adaptive picks).
    `create=true` makes a missing project in the same transaction. Bad uploads answer 4xx and store nothing
    (not even the new project). With `background=true` the file is saved and checked (type, size, project, a
    zip's directory: 4xx now), and an import job does the rest: 202 with the job (follow `GET /api/jobs/{id}`;
    its result is this route's usual answer)."""
    limit = settings.upload_max_bytes
    if background:
        saved = import_service.save_upload(db, settings, target.project, file.filename or "upload", file.file,
                                           limit=limit, create=target.create)
        params = {"project": target.project, "upload": saved.token, "filename": saved.display,
                  "suffix": saved.suffix, "every": every, "adaptive": adaptive, "create": target.create}
        try:
            job_id = submit_job(db, settings, "import", params, owner_id=user.id, via="upload")
        except BaseException:
            shutil.rmtree(import_service.upload_folder(settings, saved.token), ignore_errors=True)
            raise
        queued = ImportQueued(job=job_service.get_job(db, job_id, log_after=None), url=f"/jobs/{job_id}",
                              file=saved.display)
        return JSONResponse(queued.model_dump(mode="json"), status_code=202)
    result = import_service.import_upload(
        db, settings, target.project, file.filename or "upload", file.file, every=every, adaptive=adaptive,
        created_by=user.id, limit=limit, create=target.create,
    )
    return result.as_dict()

