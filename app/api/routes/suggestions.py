"""Machine suggestions and active learning: a project's suggester (researchers), the suggestions, one frame's.

    GET   /api/projects/{project}/suggester            settings and state (researchers)
    PUT   /api/projects/{project}/suggester            attach / detach an artifact, display, queue order, retrain N,
                                                       committee
    POST  /api/projects/{project}/suggester/refresh    recompute every frame's suggestion (a suggest job)
    POST  /api/projects/{project}/suggester/retrain    retrain the CNN now (a train-cnn job), then refresh
    POST  /api/projects/{project}/suggester/difficulty the policy's difficulty labels (a labels file) suggest
    DELETE /api/projects/{project}/suggester/difficulty  detach them
    GET   /api/projects/{project}/suggestions          the suggestions, most uncertain / disputed first (researchers)
    GET   /api/frames/{frame_id}/suggestion            one frame's, under the project's display rule
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query
from pydantic import BaseModel, Field
from sqlmodel import select

from app.api.deps import CurrentUser, DbDep, PlainInt, ProjectName, ResearcherUser, RowId, SettingsDep
from app.jobs import active_learning
from app.models import Frame, Project, QueueOrder, SuggestionDisplay, Vote
from app.schemas.common import errors
from app.schemas.suggestions import (
    DifficultyImportPublic,
    FrameSuggestion,
    SuggesterPublic,
    SuggestionsPublic,
)
from app.services import difficulty_suggestions as difficulty_service
from app.services import suggestions as suggestion_service
from app.services.errors import NotFound
from app.services.labels import check_may_label
from app.services.projects import get_project

router = APIRouter(prefix="/api", tags=["suggestions"], responses=errors(401, 403, 404))
_AS_IS = {"response_model_exclude_unset": True}

Display = Literal[tuple(d.value for d in SuggestionDisplay)]  # type: ignore[valid-type]
Order = Literal[tuple(o.value for o in QueueOrder)]  # type: ignore[valid-type]


class SuggesterPatch(BaseModel):
    artifact: str | None = Field(None, max_length=32, description="artifact id (art-...) whose classes are the "
                                 "project's letters; null detaches it; left out: unchanged")
    display: Display | None = Field(None, description='"before": annotators see it before they vote; "after": only '
                                    'on frames they voted; "hidden": never on the labelling page')
    queue_order: Order | None = Field(None, description='"breadth-first", or the active-learning orders '
                                      '"uncertainty" (lowest top probability first), "margin" and "disagreement" '
                                      "(what the committee disagrees on most first; needs committee >= 2 or an "
                                      "artifact trained with a committee)")
    retrain_every: int | None = Field(None, ge=1, le=suggestion_service.RETRAIN_EVERY_MAX,
                                      description="retrain the CNN after this many new consensus labels; null: never")
    retrain_epochs: int | None = Field(None, ge=1, le=suggestion_service.RETRAIN_EPOCHS_MAX)
    committee: int | None = Field(None, ge=1, le=suggestion_service.COMMITTEE_MAX,
                                  description="CNNs each retrain trains on its snapshot (seeds 0, 1, ...; the "
                                  "others on bootstrap samples): 1 the suggester alone, 2 or more a committee")


def _state(db: Any, project: str) -> dict[str, Any]:
    return active_learning.status(db, project)


@router.get("/projects/{project}/suggester", response_model=SuggesterPublic, **_AS_IS)
def get_suggester(project: ProjectName, _user: ResearcherUser, db: DbDep) -> dict:
    """The project's suggester: its artifact, when annotators see suggestions, the queue order, active learning
    (retrain every N new consensus labels, the running jobs, what it last did)."""
    return _state(db, project)


@router.put("/projects/{project}/suggester", response_model=SuggesterPublic, responses=errors(409, 422), **_AS_IS)
def put_suggester(project: ProjectName, body: SuggesterPatch, user: ResearcherUser, db: DbDep,
                  settings: SettingsDep) -> dict:
    """Change the suggester settings (fields left out stay). A new artifact must name exactly the project's
    labels (422 otherwise); its suggestions are then computed by a suggest job (`suggest_job` in the answer).
    The disagreement order without a committee (committee 1 and an artifact trained alone) is a 422."""
    given = body.model_fields_set
    extra: dict[str, Any] = {}
    if "artifact" in given:
        extra["artifact"] = body.artifact
    if "retrain_every" in given:
        extra["retrain_every"] = body.retrain_every
    _row, changed = suggestion_service.update_suggester(
        db, settings, project, user.id, display=body.display, queue_order=body.queue_order,
        retrain_epochs=body.retrain_epochs, committee=body.committee, **extra)
    if changed and body.artifact is not None:
        active_learning.refresh(db, settings, project, owner_id=user.id)
    return _state(db, project)


@router.post("/projects/{project}/suggester/refresh", status_code=202, response_model=SuggesterPublic,
             responses=errors(409, 422), **_AS_IS)
def refresh(project: ProjectName, user: ResearcherUser, db: DbDep, settings: SettingsDep) -> dict:
    """Recompute every frame's suggestion with the project's suggester artifact (a suggest job)."""
    job_id = active_learning.refresh(db, settings, project, owner_id=user.id)
    return {"job_id": job_id, **_state(db, project)}


@router.post("/projects/{project}/suggester/retrain", status_code=202, response_model=SuggesterPublic,
             responses=errors(409, 422), **_AS_IS)
def retrain(project: ProjectName, user: ResearcherUser, db: DbDep, settings: SettingsDep) -> dict:
    """Retrain the CNN on the project's consensus labels now (a snapshot and a train-cnn job); when it succeeds,
    its artifact becomes the suggester and the suggestions are refreshed. 409 while a retrain runs."""
    job_id = active_learning.start_retrain(db, settings, project, owner_id=user.id)
    return {"job_id": job_id, **_state(db, project)}


@router.get("/projects/{project}/suggestions", response_model=SuggestionsPublic, responses=errors(422), **_AS_IS)
def list_suggestions(
    project: ProjectName, _user: ResearcherUser, db: DbDep,
    order: Annotated[Literal["uncertainty", "disagreement", "frame"],
                     Query(description="most uncertain first, most disputed by the committee first, or frame order")]
    = "uncertainty",
    limit: Annotated[int, Query(ge=1, le=5000), PlainInt] = 500,
) -> dict:
    """Each frame's suggestion (label, confidence, margin, uncertainty, committee disagreement, probabilities)
    beside its consensus."""
    return suggestion_service.list_suggestions(db, project, limit=limit, order=order)


@router.get("/frames/{frame_id}/suggestion", response_model=FrameSuggestion, **_AS_IS)
def frame_suggestion(frame_id: RowId, user: CurrentUser, db: DbDep) -> dict:
    """The frame's machine suggestion as the labelling page may show it to you: with the project's display
    "after", only once you voted on the frame; `suggestion` is null when there is none to show."""
    with db.read() as session:
        frame = session.get(Frame, frame_id)
        if frame is None:
            raise NotFound(f"no frame with id {frame_id}")
        project = session.get(Project, frame.project_id)
        check_may_label(project, user.id)
        mine = session.exec(select(Vote.label).where(Vote.frame_id == frame_id, Vote.user_id == user.id)).first()
        suggestion, after_vote = suggestion_service.for_annotator(session, project, frame_id, mine)
        return {"frame_id": frame_id, "my_vote": mine, "suggestion": suggestion, "suggestion_after_vote": after_vote}


class DifficultyRow(BaseModel):
    """One row of a `dasip difficulty label` file (its other fields may be sent; they are not read)."""

    episode_name: str = Field(min_length=1, max_length=255, description="STORE/epNNNN, as the import names it")
    step: int = Field(ge=0, le=10**9, description="the frame's index in its episode")
    label: Literal["L", "H"]
    soft_H: float = Field(ge=0, le=1, description="share of the inference seeds whose gain says H")
    phase_budget: str | None = Field(None, max_length=8, description="the oracle letter and + / -, e.g. C+")


class DifficultyImport(BaseModel):
    """A difficulty labels document (OUT.json of `dasip difficulty label`; the suggester page sends only the
    fields read here, so a large file fits the body limit) and how to use it."""

    format: Literal["dasip-difficulty"]
    format_version: int
    env: str | None = Field(None, max_length=64)
    store: dict[str, Any] | None = None
    checkpoint: str | None = Field(None, max_length=1000)
    measure: dict[str, Any] | None = None
    rule: dict[str, Any] | None = None
    rows: list[DifficultyRow] = Field(min_length=1, max_length=difficulty_service.ROWS_MAX)
    file: str | None = Field(None, max_length=255, description="the file's name, for the suggester page")
    display: Display | None = Field(None, description="when annotators see the suggestions (left out: unchanged)")
    map: dict[str, str] | None = Field(None, max_length=64, description="file key (L, H, or a phase_budget "
                                       "such as C+) -> project letter; default L -> L, H -> H")


def _known_project(project: ProjectName, user: ResearcherUser, db: DbDep) -> str:
    """The project's name once the caller is a researcher and it exists: an unknown project is a 404 before the
    body is validated (a dependency runs before the body is read)."""
    with db.read() as session:
        get_project(session, project)
    return project


@router.post("/projects/{project}/suggester/difficulty", response_model=DifficultyImportPublic,
             responses=errors(422), **_AS_IS)
def import_difficulty(project: Annotated[str, Depends(_known_project)], user: ResearcherUser, db: DbDep,
                      body: DifficultyImport) -> dict:
    """Make the policy's difficulty labels the project's suggester: rows matched to frames by episode name and
    step, confidence = the seeds' share for the label; a suggester artifact is detached. 422 for a file of
    another env, one with no matching frame, or labels the project cannot name."""
    doc = body.model_dump(exclude={"file", "display", "map"})
    result = difficulty_service.import_difficulty(db, project, doc, user_id=user.id, file_name=body.file,
                                                  mapping=body.map, display=body.display)
    return {**result, "suggester": _state(db, project)}


@router.delete("/projects/{project}/suggester/difficulty", response_model=SuggesterPublic, **_AS_IS)
def remove_difficulty(project: ProjectName, user: ResearcherUser, db: DbDep) -> dict:
    """Detach the difficulty labels and remove their suggestions (nothing changes when they are not attached)."""
    difficulty_service.remove_difficulty(db, project, user_id=user.id)
    return _state(db, project)
