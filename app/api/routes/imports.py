"""Imports for researchers: upload a dataset file (any format of the episode store's importers)."""

from __future__ import annotations

from fastapi import APIRouter, File, Form, Request, UploadFile

from app.api.deps import DbDep, ResearcherUser, SettingsDep
from app.services import imports as import_service
from app.services.errors import TooLarge

router = APIRouter(prefix="/api/projects", tags=["imports"])


@router.get("/{project}/imports")
def list_imports(project: str, _user: ResearcherUser, db: DbDep) -> list[dict]:
    return import_service.list_datasets(db, project)


@router.post("/{project}/imports", status_code=201)
def upload(
    project: str,
    request: Request,
    user: ResearcherUser,
    db: DbDep,
    settings: SettingsDep,
    file: UploadFile = File(..., description=".zip (zarr / LeRobot / image folder), .hdf5 (robomimic) or a video"),
    every: int = Form(5),
    adaptive: bool = Form(True),
) -> dict:
    """Import an uploaded file: its episodes, and frames picked every `every` steps (+ adaptive picks).
    Bad uploads answer 4xx and store nothing."""
    limit = settings_upload_limit(settings)
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit + 1024 * 1024:
        raise TooLarge(f"upload larger than the limit of {limit} bytes")
    result = import_service.import_upload(
        db, settings, project, file.filename or "upload", file.file, every=every, adaptive=adaptive,
        created_by=user.id, limit=limit,
    )
    return result.as_dict()


def settings_upload_limit(settings) -> int:  # type: ignore[no-untyped-def]
    value = settings.extra.get("upload_max_bytes") if settings.extra else None
    return int(value) if value else import_service.DEFAULT_UPLOAD_LIMIT
