"""Label snapshots (researchers): freeze the consensus labels for training; list and read them."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import DbDep, ProjectName, ResearcherUser, SnapshotId
from app.schemas.common import errors
from app.schemas.snapshots import SnapshotPublic
from app.services import snapshots as snapshot_service
from app.services.errors import NotFound

# Every route: researchers only (401, 403); 404 for a project or snapshot that is not there.
router = APIRouter(prefix="/api/projects", tags=["snapshots"], responses=errors(401, 403, 404))


@router.post("/{project}/snapshots", status_code=201, response_model=SnapshotPublic, responses=errors(409, 422))
def create(project: ProjectName, user: ResearcherUser, db: DbDep) -> dict:
    """Freeze the resolved frames now; unchanged labels give back the existing snapshot (same id and hash)."""
    return snapshot_service.create_snapshot(project, db, created_by=user.id).as_dict()


@router.get("/{project}/snapshots", response_model=list[SnapshotPublic])
def list_snapshots(project: ProjectName, _user: ResearcherUser, db: DbDep) -> list[dict]:
    return [s.as_dict() for s in snapshot_service.list_snapshots(project, db)]


@router.get("/{project}/snapshots/{snapshot_id}", response_model=SnapshotPublic)
def get_snapshot(project: ProjectName, snapshot_id: SnapshotId, _user: ResearcherUser, db: DbDep) -> dict:
    info = snapshot_service.get_snapshot(snapshot_id, db)
    if info.project != project:
        raise NotFound(f"no snapshot {snapshot_id!r} in project {project!r}")
    return info.as_dict()
