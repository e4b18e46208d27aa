"""Projects, addressed by name: list, read, create and change (admins), the queue, progress, agreement."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Response
from pydantic import BaseModel, Field
from sqlmodel import select

from app.api.deps import MAX_ID, AdminUser, CurrentUser, DbDep, ProjectName, ResearcherUser
from app.models import User
from app.schemas.common import as_declared, errors
from app.schemas.frames import QueuedFrame
from app.schemas.projects import (
    AgreementPublic,
    EpisodeSummary,
    PresetPublic,
    ProgressPublic,
    ProjectDetail,
    ProjectPublic,
)
from app.services import agreement as agreement_service
from app.services import presets as preset_service
from app.services import projects as project_service
from app.services import queue as queue_service
from app.services import stuck as stuck_service
from app.services.episodes import list_episodes as list_eps

# Every route: 401 without a login; 404 for a project name that names none (a malformed one included).
router = APIRouter(prefix="/api/projects", tags=["projects"], responses=errors(401))
presets_router = APIRouter(prefix="/api", tags=["projects"], responses=errors(401))
# The services answer dicts: they are sent with exactly their keys (a field the model makes optional is left
# out where the service leaves it out, not sent as null).
_AS_IS = {"response_model_exclude_unset": True}


# Every text has a bound: a project is in every `GET /api/projects` answer.
TITLE_MAX, DESCRIPTION_MAX = 200, 4000


class LabelIn(BaseModel):
    letter: str = Field(max_length=8, description="one upper-case letter or digit")
    name: str | None = Field(None, max_length=64)
    description: str | None = Field(None, max_length=2000, description="markdown, no HTML")
    examples: list[Annotated[int, Field(ge=1, le=MAX_ID)]] | None = Field(
        None, max_length=project_service.MAX_EXAMPLES, description="ids of frames of the project that show it")


class ConsensusIn(BaseModel):
    rule: Literal["majority", "plurality"] = Field(
        description='"majority": more than half of the votes; "plurality": the most votes, at least min_share')
    min_share: float = Field(0.0, ge=0.0, le=1.0, description="plurality only: the least share of the votes")


class NewProject(BaseModel):
    name: str = Field(max_length=64)
    title: str = Field("", max_length=TITLE_MAX)
    description: str = Field("", max_length=DESCRIPTION_MAX)
    labels: list[LabelIn] | None = Field(None, max_length=36)  # default: the paper's six (I N G S C E)
    k: int = Field(3, ge=1, le=project_service.MAX_K)


class ProjectPatch(BaseModel):
    title: str | None = Field(None, max_length=TITLE_MAX)
    description: str | None = Field(None, max_length=DESCRIPTION_MAX)
    labels: list[LabelIn] | None = Field(None, max_length=36)
    k: int | None = Field(None, ge=1, le=project_service.MAX_K)
    consensus: ConsensusIn | None = None
    guidelines: str | None = Field(None, max_length=project_service.GUIDELINES_MAX, description="markdown, no HTML")
    labellers: list[Annotated[str, Field(max_length=64)]] | None = Field(
        None, max_length=project_service.LABELLERS_MAX,
        description="names of the accounts that may label (null: every account; left out: unchanged)")


def _labels(labels: list[LabelIn] | None) -> list[dict[str, Any]] | None:
    return None if labels is None else [label.model_dump(exclude_none=True) for label in labels]


def _public(session: Any, row: Any, counts: dict[str, int] | None = None) -> dict[str, Any]:
    """project_dict with `labellers` as names (None: every account may label)."""
    out = project_service.project_dict(row, counts)
    if row.labellers is not None:
        out["labellers"] = sorted(session.exec(select(User.name).where(User.id.in_(row.labellers or [-1]))).all())
    return out


@presets_router.get("/label-presets", response_model=list[PresetPublic], **_AS_IS)
def label_presets(_user: CurrentUser) -> list[dict]:
    """Label-set presets: what each letter means on a task (Push-T, Lift, the paper's generic descriptions),
    with guidelines; the settings page applies one to the form."""
    return preset_service.list_presets()


@router.get("", response_model=list[ProjectPublic], **_AS_IS)
def list_projects(user: CurrentUser, db: DbDep) -> list[dict]:
    out = []
    with db.read() as session:
        for project in project_service.list_projects(db):
            out.append(_public(session, project, project_service.project_counts(session, project)))
    return out


@router.post("", status_code=201, response_model=ProjectPublic, responses=errors(403, 409, 413, 422), **_AS_IS)
def create_project(body: NewProject, admin: AdminUser, db: DbDep) -> dict:
    project = project_service.create_project(
        db, body.name, title=body.title, description=body.description, labels=_labels(body.labels), k=body.k,
        created_by=admin.id,
    )
    with db.read() as session:
        return _public(session, project)


@router.get("/{project}", response_model=ProjectDetail, responses=errors(404), **_AS_IS)
def get_project(project: ProjectName, user: CurrentUser, db: DbDep) -> dict:
    """The project's label set (letters, names, descriptions), k, counts (with `stuck`: open frames that cannot
    get their k votes from the project's annotators), votes per minute by mode (everyone's,
    simulated annotators left out), and the caller's progress with their own votes per minute by mode."""
    with db.read() as session:
        row = project_service.get_project(session, project)
        out = _public(session, row, project_service.project_counts(session, row))
        out["counts"]["stuck"] = stuck_service.stuck_count(session, row)  # open frames that cannot get k votes
        out["votes_per_minute"] = agreement_service.votes_per_minute(agreement_service.mode_rates(session, row.id))
        out["progress"] = queue_service.progress_in(session, row, user.id)
        mine = agreement_service.mode_rates(session, row.id, user.id)
        out["progress"]["votes_per_minute"] = agreement_service.votes_per_minute(mine)
    return out


@router.patch("/{project}", response_model=ProjectPublic, responses=errors(403, 404, 409, 413, 422), **_AS_IS)
def update_project(project: ProjectName, body: ProjectPatch, _admin: AdminUser, db: DbDep) -> dict:
    """Change the project's settings: title, description, label set (letters only before the first vote;
    descriptions markdown without HTML; example frames of the project), k (at most the annotators who may
    label), the consensus rule, guidelines (markdown without HTML) and who may label."""
    extra: dict[str, Any] = {}
    if "labellers" in body.model_fields_set:
        extra["labellers"] = body.labellers
    row = project_service.update_project(
        db, project, title=body.title, description=body.description, labels=_labels(body.labels), k=body.k,
        consensus_rule=body.consensus.rule if body.consensus else None,
        min_share=body.consensus.min_share if body.consensus else None, guidelines=body.guidelines, **extra,
    )
    with db.read() as session:
        return _public(session, row)


@router.get("/{project}/next", response_model=QueuedFrame, **_AS_IS,
            responses={204: {"description": "nothing left to label for you"}, **errors(403, 404)})
def next_frame(project: ProjectName, user: CurrentUser, db: DbDep) -> Any:
    """The next frame to label (leased to you for a short while), or 204 when nothing is left for you. 403
    when the project names who may label and you are not one of them."""
    frame = queue_service.next_frame(db, user.id, project, with_progress=True)
    if frame is None:
        return Response(status_code=204)
    return as_declared(frame)


@router.get("/{project}/progress", response_model=ProgressPublic, responses=errors(404), **_AS_IS)
def progress(project: ProjectName, user: CurrentUser, db: DbDep) -> dict:
    """Your progress: done today (UTC), done in all, frames still open to you."""
    return queue_service.progress(db, user.id, project)


@router.get("/{project}/episodes", response_model=list[EpisodeSummary], responses=errors(404), **_AS_IS)
def list_episodes(project: ProjectName, user: CurrentUser, db: DbDep) -> list[dict]:
    return list_eps(db, project, user.id)


@router.get("/{project}/agreement", response_model=AgreementPublic, responses=errors(403, 404), **_AS_IS)
def agreement(project: ProjectName, _user: ResearcherUser, db: DbDep) -> dict:
    """Fleiss' kappa, Krippendorff's alpha (overall and per label), annotator-vs-annotator confusion,
    per-annotator agreement with consensus and votes per hour, votes per minute by mode, frames in review,
    progress, and the phase-grammar check."""
    return agreement_service.agreement(db, project)


