"""Label exports for researchers: jsonl, csv, parquet, imagefolder (zip)."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse
from starlette.background import BackgroundTask

from app.api.deps import DbDep, ProjectName, ResearcherUser, SettingsDep
from app.schemas.common import errors, file_response
from app.services import exports as export_service

router = APIRouter(prefix="/api/projects", tags=["exports"], responses=errors(401, 403, 404))

_SUFFIX = {"jsonl": "jsonl", "csv": "csv", "parquet": "parquet", "imagefolder": "zip"}


@router.get("/{project}/export", response_class=FileResponse, responses={
    **file_response(*export_service.MEDIA_TYPES.values(), description="the labels in the asked format"),
    **errors(409, 422)})
def export(project: ProjectName, user: ResearcherUser, db: DbDep, settings: SettingsDep, format: str = "jsonl") -> FileResponse:
    """The project's resolved frames as a file. The snapshot id and content hash are in every row and in the
    X-DASIP-Snapshot / X-DASIP-Snapshot-Hash headers; X-DASIP-Left-Out counts the frames without a consensus
    label and X-DASIP-Left-Out-Why says why (`waiting=N; stuck=N; review=N`)."""
    export_service.check_format(format)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=".export-", dir=settings.data_dir))
    try:
        result = export_service.export_labels(
            db, settings, project, format, work / f"{project}.{_SUFFIX[format]}", created_by=user.id
        )
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    filename = f"{project}-{result.snapshot.id}.{_SUFFIX[format]}"
    return FileResponse(
        result.path,
        media_type=export_service.MEDIA_TYPES[format],
        filename=filename,
        headers={
            "X-DASIP-Snapshot": result.snapshot.id, "X-DASIP-Snapshot-Hash": result.snapshot.content_hash,
            # what the file does not hold: frames without a consensus label, and why
            "X-DASIP-Left-Out": str(result.left_out["total"]),
            "X-DASIP-Left-Out-Why": "; ".join(f"{key}={result.left_out[key]}" for key in ("waiting", "stuck", "review")),
        },
        background=BackgroundTask(shutil.rmtree, work, ignore_errors=True),
    )
