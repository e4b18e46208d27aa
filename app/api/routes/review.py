"""The review queue: frames with a tie or too many "unsure" votes and stuck frames; researchers' adjudications
and the remedies for stuck frames (reassign, a frame's own k)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from pydantic import BaseModel, Field

from app.api.deps import DbDep, PlainInt, ProjectName, ResearcherUser, RowId
from app.schemas.common import errors
from app.schemas.frames import ConsensusPublic
from app.schemas.review import KLowered, Reassigned, ReviewQueue, StuckReport
from app.services import projects as project_service
from app.services import review as review_service
from app.services import stuck as stuck_service
from app.services import votes as vote_service

# Every route: researchers only (401, 403), and 404 for a project or frame that is not there.
router = APIRouter(prefix="/api", tags=["review"], responses=errors(401, 403, 404))
_AS_IS = {"response_model_exclude_unset": True}  # the services' dicts go out with exactly their keys
_WRITE = errors(409, 413, 422)


class AdjudicationBody(BaseModel):
    label: str = Field(max_length=16)


@router.get("/projects/{project}/review", response_model=ReviewQueue, responses=errors(422), **_AS_IS)
def review_queue(project: ProjectName, _user: ResearcherUser, db: DbDep,
                 limit: Annotated[int, Query(ge=1, le=2000), PlainInt] = 200) -> dict:
    return review_service.review_queue(db, project, limit=limit)


@router.put("/frames/{frame_id}/adjudication", response_model=ConsensusPublic, responses=_WRITE, **_AS_IS)
def adjudicate(frame_id: RowId, body: AdjudicationBody, user: ResearcherUser, db: DbDep) -> dict:
    """Decide a frame's label; the consensus records method "adjudicated"."""
    return vote_service.adjudicate(db, user.id, frame_id, body.label)


@router.delete("/frames/{frame_id}/adjudication", response_model=ConsensusPublic, responses=errors(409),
               **_AS_IS)
def withdraw(frame_id: RowId, user: ResearcherUser, db: DbDep) -> dict:
    """Withdraw the adjudication: the frame resolves from its votes again."""
    return vote_service.adjudicate(db, user.id, frame_id, None)


class ReassignBody(BaseModel):
    user: str | None = Field(None, max_length=64, description="whose skip to clear (everyone's when left out)")


class FrameKBody(BaseModel):
    k: int = Field(ge=1, le=16, description="the frame's own k: at least its votes so far, below its k now")
    reason: str = Field(max_length=stuck_service.REASON_MAX, description="why the frame may have fewer votes")


@router.get("/projects/{project}/stuck", response_model=StuckReport, responses=errors(422), **_AS_IS)
def stuck_frames(project: ProjectName, _user: ResearcherUser, db: DbDep,
                 limit: Annotated[int, Query(ge=0, le=2000), PlainInt] = 200) -> dict:
    """Open frames that cannot get their k votes from the project's annotators (who voted, who skipped, how
    many can still vote), in episode order."""
    with db.read() as session:
        return stuck_service.find_stuck(session, project_service.get_project(session, project), limit=limit)


@router.post("/frames/{frame_id}/reassign", response_model=Reassigned, responses=_WRITE, **_AS_IS)
def reassign(frame_id: RowId, body: ReassignBody, user: ResearcherUser, db: DbDep) -> dict:
    """Clear a skip (one annotator's, or everyone's): the queue hands the frame to them again."""
    return stuck_service.reassign(db, user.id, frame_id, body.user)


@router.put("/frames/{frame_id}/k", response_model=KLowered, responses=_WRITE, **_AS_IS)
def lower_k(frame_id: RowId, body: FrameKBody, user: ResearcherUser, db: DbDep) -> dict:
    """Lower this frame's k (it needs fewer votes than the project's k), with the reason recorded."""
    return stuck_service.lower_k(db, user.id, frame_id, body.k, body.reason)
