"""The artifact registry (researchers): list and compare classifier artifacts, read one, download it as a zip."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path as FsPath

from fastapi import APIRouter, Path
from fastapi.responses import FileResponse
from starlette.background import BackgroundTask

from app.api.deps import DbDep, ResearcherUser, SettingsDep
from app.schemas.artifacts import ArtifactDetail, ArtifactPublic
from app.schemas.common import errors, file_response
from app.services import artifacts as artifact_service

# Every route: researchers only (401, 403); 404 for an artifact that is not there.
router = APIRouter(prefix="/api/artifacts", tags=["artifacts"], responses=errors(401, 403, 404))
_AS_IS = {"response_model_exclude_unset": True}  # the services' dicts go out with exactly their keys

ArtifactId = Path(pattern=artifact_service.ARTIFACT_ID_RE.pattern, description="artifact id (art-...)")


@router.get("", response_model=list[ArtifactPublic], **_AS_IS)
def list_artifacts(_user: ResearcherUser, db: DbDep, project: str | None = None, snapshot: str | None = None,
                   kind: str | None = None) -> list[dict]:
    """Newest first, each with its metrics summary (accuracy, macro F1, majority baseline, latency)."""
    return artifact_service.list_artifacts(db, project=project, snapshot=snapshot, kind=kind)


@router.get("/{artifact_id}", response_model=ArtifactDetail, responses=errors(409), **_AS_IS)
def get_artifact(_user: ResearcherUser, db: DbDep, settings: SettingsDep, artifact_id: str = ArtifactId) -> dict:
    """The registry row plus the manifest (full metrics, mapping, preprocessing, params); `damaged` if it fails
    its checks."""
    return artifact_service.get_artifact(db, settings, artifact_id)


@router.get("/{artifact_id}/download", response_class=FileResponse,
            responses={**file_response("application/zip", description="the artifact folder"), **errors(409)})
def download(_user: ResearcherUser, db: DbDep, settings: SettingsDep,
             artifact_id: str = ArtifactId) -> FileResponse:
    """The artifact folder as a zip (verified first: a damaged artifact answers 409 naming the file)."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    work = FsPath(tempfile.mkdtemp(prefix=".download-", dir=settings.data_dir))
    try:
        path = artifact_service.zip_to(db, settings, artifact_id, work / f"{artifact_id}.zip")
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return FileResponse(path, media_type="application/zip", filename=f"{artifact_id}.zip",
                        background=BackgroundTask(shutil.rmtree, work, ignore_errors=True))


@router.get("/{artifact_id}/confusion.png", response_class=FileResponse,
            responses={**file_response("image/png", description="the plot"), **errors(409)})
def confusion(_user: ResearcherUser, db: DbDep, settings: SettingsDep,
              artifact_id: str = ArtifactId) -> FileResponse:
    """The confusion-matrix plot of the held-out split."""
    return FileResponse(artifact_service.confusion_png(db, settings, artifact_id), media_type="image/png",
                        headers={"Cache-Control": "private, max-age=3600"})
