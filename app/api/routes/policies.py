"""The policy registry (researchers): SIP checkpoints that rollout and calibrate jobs name by id, and the episode
stores a policy-train job can learn from."""

from __future__ import annotations

from fastapi import APIRouter, Path
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from app.api.deps import DbDep, ResearcherUser, SettingsDep
from app.schemas.common import errors, file_response
from app.schemas.policies import PolicyDetail, PolicyPublic, TrainingStore
from app.services import policies as policy_service
from app.services.policies import training_stores

# Every route: researchers only (401, 403).
router = APIRouter(prefix="/api/policies", tags=["policies"], responses=errors(401, 403))
_AS_IS = {"response_model_exclude_unset": True}  # the services' dicts go out with exactly their keys

PolicyId = Path(pattern=policy_service.POLICY_ID_RE.pattern, description="policy id (pol-... or repo-...)")


@router.get("", response_model=list[PolicyPublic], **_AS_IS)
def list_policies(_user: ResearcherUser, db: DbDep, settings: SettingsDep) -> list[dict]:
    """Checkpoints of succeeded policy-train jobs and imports (newest first), then the repo's checkpoints/."""
    return policy_service.list_policies(db, settings)


@router.get("/datasets", response_model=list[TrainingStore], **_AS_IS)
async def training_data(_user: ResearcherUser, db: DbDep, settings: SettingsDep) -> list[dict]:
    """Episode stores of the data dir (with their project, if imported) and whether they can train a policy."""
    return await run_in_threadpool(training_stores, db, settings)


@router.get("/{policy_id}", response_model=PolicyDetail, responses=errors(404), **_AS_IS)
def get_policy(_user: ResearcherUser, db: DbDep, settings: SettingsDep, policy_id: str = PolicyId) -> dict:
    """One checkpoint: where it came from, its configuration, its files."""
    return policy_service.get_policy(db, settings, policy_id)


@router.get("/{policy_id}/loss.png", response_class=FileResponse,
            responses={**file_response("image/png", description="the plot"), **errors(404)})
def loss_plot(_user: ResearcherUser, db: DbDep, settings: SettingsDep, policy_id: str = PolicyId) -> FileResponse:
    """The training loss curve."""
    return FileResponse(policy_service.loss_png(db, settings, policy_id), media_type="image/png")
