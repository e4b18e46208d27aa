"""The review queue: frames with a tie or too many "unsure" votes, and researchers' adjudications."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel

from app.api.deps import DbDep, ProjectName, ResearcherUser, RowId
from app.services import review as review_service
from app.services import votes as vote_service

router = APIRouter(prefix="/api", tags=["review"])


class AdjudicationBody(BaseModel):
    label: str


@router.get("/projects/{project}/review")
def review_queue(project: ProjectName, _user: ResearcherUser, db: DbDep, limit: int = 200) -> dict:
    return review_service.review_queue(db, project, limit=min(max(limit, 1), 2000))


@router.put("/frames/{frame_id}/adjudication")
def adjudicate(frame_id: RowId, body: AdjudicationBody, user: ResearcherUser, db: DbDep) -> dict:
    """Decide a frame's label; the consensus records method "adjudicated"."""
    return vote_service.adjudicate(db, user.id, frame_id, body.label)


@router.delete("/frames/{frame_id}/adjudication")
def withdraw(frame_id: RowId, user: ResearcherUser, db: DbDep) -> dict:
    """Withdraw the adjudication: the frame resolves from its votes again."""
    return vote_service.adjudicate(db, user.id, frame_id, None)
