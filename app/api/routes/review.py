"""The review queue: frames with a tie or too many "unsure" votes, and researchers' adjudications."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from pydantic import BaseModel, Field

from app.api.deps import DbDep, PlainInt, ProjectName, ResearcherUser, RowId
from app.services import review as review_service
from app.services import votes as vote_service

router = APIRouter(prefix="/api", tags=["review"])


class AdjudicationBody(BaseModel):
    label: str = Field(max_length=16)


@router.get("/projects/{project}/review")
def review_queue(project: ProjectName, _user: ResearcherUser, db: DbDep,
                 limit: Annotated[int, Query(ge=1, le=2000), PlainInt] = 200) -> dict:
    return review_service.review_queue(db, project, limit=limit)


@router.put("/frames/{frame_id}/adjudication")
def adjudicate(frame_id: RowId, body: AdjudicationBody, user: ResearcherUser, db: DbDep) -> dict:
    """Decide a frame's label; the consensus records method "adjudicated"."""
    return vote_service.adjudicate(db, user.id, frame_id, body.label)


@router.delete("/frames/{frame_id}/adjudication")
def withdraw(frame_id: RowId, user: ResearcherUser, db: DbDep) -> dict:
    """Withdraw the adjudication: the frame resolves from its votes again."""
    return vote_service.adjudicate(db, user.id, frame_id, None)
