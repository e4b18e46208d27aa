"""Quality control: gold frames, reviewers' accept / reject with a comment, undo of an adjudication, the
spot-check sample, and each annotator's own quality (app/services/quality.py)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query
from pydantic import BaseModel, Field

from app.api.deps import CurrentUser, DbDep, PlainInt, ProjectName, ResearcherUser, RowId
from app.schemas.common import errors
from app.schemas.frames import ConsensusPublic
from app.schemas.quality import Adjudication, GoldReport, GoldSet, MyQuality, ReviewOutcome, SpotCheckFrame
from app.services import projects as project_service
from app.services import quality as quality_service

# Every route: 401 without a login, 404 for a project or frame that is not there; all but my-quality are for
# researchers (403).
router = APIRouter(prefix="/api", tags=["quality"], responses=errors(401, 404))
_AS_IS = {"response_model_exclude_unset": True}  # the services' dicts go out with exactly their keys


class GoldBody(BaseModel):
    label: str = Field(max_length=16, description="the frame's known answer: one of the project's letters")


class ReviewBody(BaseModel):
    decision: Literal["accept", "reject"]
    comment: str = Field("", max_length=quality_service.COMMENT_MAX,
                         description="what the frame's annotators read (required for a rejection)")


@router.put("/frames/{frame_id}/gold", response_model=GoldSet, responses=errors(403, 409, 413, 422), **_AS_IS)
def set_gold(frame_id: RowId, body: GoldBody, user: ResearcherUser, db: DbDep) -> dict:
    """Make the frame a gold frame with this answer. It stays in the queue; annotators are not told."""
    return quality_service.set_gold(db, user.id, frame_id, body.label)


@router.delete("/frames/{frame_id}/gold", response_model=GoldSet, responses=errors(403, 409), **_AS_IS)
def unset_gold(frame_id: RowId, user: ResearcherUser, db: DbDep) -> dict:
    return quality_service.set_gold(db, user.id, frame_id, None)


@router.get("/projects/{project}/gold", response_model=GoldReport, responses=errors(403), **_AS_IS)
def gold(project: ProjectName, _user: ResearcherUser, db: DbDep) -> dict:
    """The gold frames with their votes, and each annotator's accuracy on them."""
    with db.read() as session:
        return quality_service.gold_report(session, project_service.get_project(session, project).id)


@router.post("/frames/{frame_id}/review", response_model=ReviewOutcome, responses=errors(403, 409, 413, 422),
             **_AS_IS)
def review(frame_id: RowId, body: ReviewBody, user: ResearcherUser, db: DbDep) -> dict:
    """Accept or reject the frame's votes (it must have all of them), with a comment its annotators see. A
    rejected frame goes to review until it is adjudicated or the rejection is withdrawn."""
    return quality_service.review_frame(db, user.id, frame_id, body.decision, body.comment)


@router.delete("/frames/{frame_id}/review", response_model=ReviewOutcome, responses=errors(403, 409), **_AS_IS)
def withdraw_review(frame_id: RowId, user: ResearcherUser, db: DbDep) -> dict:
    return quality_service.review_frame(db, user.id, frame_id, None)


@router.post("/frames/{frame_id}/adjudication/undo", response_model=ConsensusPublic, responses=errors(403, 409),
             **_AS_IS)
def undo_adjudication(frame_id: RowId, user: ResearcherUser, db: DbDep) -> dict:
    """Put back what the frame's last adjudication replaced (an earlier decision, or the votes' own result)."""
    return quality_service.undo_adjudication(db, user.id, frame_id)


@router.get("/projects/{project}/adjudications", response_model=list[Adjudication], responses=errors(403, 422),
            **_AS_IS)
def adjudications(project: ProjectName, _user: ResearcherUser, db: DbDep,
                  limit: Annotated[int, Query(ge=1, le=500), PlainInt] = 50) -> list[dict]:
    """Adjudicated frames, newest first."""
    with db.read() as session:
        return quality_service.adjudications(session, project_service.get_project(session, project).id, limit)


@router.get("/projects/{project}/spot-check", response_model=list[SpotCheckFrame], responses=errors(403, 422),
            **_AS_IS)
def spot_check(project: ProjectName, _user: ResearcherUser, db: DbDep,
               n: Annotated[int, Query(ge=1, le=200), PlainInt] = 10) -> list[dict]:
    """A random sample of agreed frames nobody reviewed yet, to accept or reject."""
    with db.read() as session:
        return quality_service.spot_check(session, project_service.get_project(session, project).id, n)


@router.get("/projects/{project}/my-quality", response_model=MyQuality, **_AS_IS)
def my_quality(project: ProjectName, user: CurrentUser, db: DbDep) -> dict:
    """Your agreement with the consensus, your accuracy on gold frames, and reviewers' decisions and comments
    on frames you voted."""
    with db.read() as session:
        return quality_service.my_quality(session, project_service.get_project(session, project).id, user.id)
