"""Imports for researchers: upload a dataset file (any format of the episode store's importers)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import APIRouter, Depends, File, Form, Request, UploadFile

from app.api.deps import DbDep, ProjectName, ResearcherUser, SettingsDep
from app.services import imports as import_service
from app.services.errors import TooLarge
from app.services.projects import get_project

router = APIRouter(prefix="/api/projects", tags=["imports"])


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


@router.get("/{project}/imports")
def list_imports(project: ProjectName, _user: ResearcherUser, db: DbDep) -> list[dict]:
    return import_service.list_datasets(db, project)


@router.post("/{project}/imports", status_code=201)
def upload(
    request: Request,
    user: ResearcherUser,
    target: Target,
    db: DbDep,
    settings: SettingsDep,
    file: UploadFile = File(..., description=".zip (zarr / LeRobot / image folder), .hdf5 (robomimic) or a video"),
    every: int = Form(5),
    adaptive: bool = Form(True),
) -> dict:
    """Import an uploaded file: its episodes, and frames picked every `every` steps (+ adaptive picks).
    `create=true` makes a missing project in the same transaction. Bad uploads answer 4xx and store nothing
    (not even the new project)."""
    limit = settings.upload_max_bytes
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit + 1024 * 1024:
        raise TooLarge(f"upload larger than the limit of {limit} bytes")
    result = import_service.import_upload(
        db, settings, target.project, file.filename or "upload", file.file, every=every, adaptive=adaptive,
        created_by=user.id, limit=limit, create=target.create,
    )
    return result.as_dict()

