"""Episodes: their sampled frames with the caller's votes (timeline view), and timeline-mode segments."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, Field

from app.api.deps import MAX_ID, CurrentUser, DbDep, RowId
from app.services import episodes as episode_service
from app.services import votes as vote_service

router = APIRouter(prefix="/api/episodes", tags=["episodes"])


class SegmentBody(BaseModel):
    start: int = Field(ge=0, le=MAX_ID, description="first step index, inclusive")
    end: int = Field(ge=0, le=MAX_ID, description="last step index, inclusive")
    label: str = Field(max_length=16)


class TimelineBody(BaseModel):
    segments: list[SegmentBody] = Field(max_length=10000)


@router.get("/{episode_id}")
def get_episode(episode_id: RowId, user: CurrentUser, db: DbDep) -> dict:
    """The episode's sampled frames in order, each with your own vote."""
    return episode_service.episode_detail(db, episode_id, user.id)


@router.put("/{episode_id}/timeline")
def put_timeline(episode_id: RowId, body: TimelineBody, user: CurrentUser, db: DbDep) -> dict:
    """Episode-timeline mode: every sampled frame inside a segment gets your vote for the segment's label
    (where the frame has a free slot or you voted it before). Segments must not overlap."""
    segments = [vote_service.Segment(s.start, s.end, s.label) for s in body.segments]
    return vote_service.apply_timeline(db, user.id, episode_id, segments)
