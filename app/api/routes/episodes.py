"""Episodes: their sampled frames with the caller's votes (timeline view), timeline-mode segments, and the
motion context around a frame (every step of the episode store, at the recorded rate)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, Request, Response
from pydantic import BaseModel, Field

from app.api.deps import MAX_ID, CurrentUser, DbDep, PlainInt, RowId, SettingsDep
from app.schemas.common import errors, file_response
from app.schemas.episodes import ClipPublic, EpisodePublic, TimelineResult
from app.services import clips as clip_service
from app.services import episodes as episode_service
from app.services import votes as vote_service

# Every route: 401 without a login, 404 for an episode (or step) that is not there.
router = APIRouter(prefix="/api/episodes", tags=["episodes"], responses=errors(401, 404))
_AS_IS = {"response_model_exclude_unset": True}  # the services' dicts go out with exactly their keys


class SegmentBody(BaseModel):
    start: int = Field(ge=0, le=MAX_ID, description="first step index, inclusive")
    end: int = Field(ge=0, le=MAX_ID, description="last step index, inclusive")
    label: str = Field(max_length=16)


class TimelineBody(BaseModel):
    segments: list[SegmentBody] = Field(max_length=10000)


@router.get("/{episode_id}", response_model=EpisodePublic, **_AS_IS)
def get_episode(episode_id: RowId, user: CurrentUser, db: DbDep) -> dict:
    """The episode's sampled frames in order, each with your own vote."""
    return episode_service.episode_detail(db, episode_id, user.id)


@router.put("/{episode_id}/timeline", response_model=TimelineResult, responses=errors(403, 409, 413, 422),
            **_AS_IS)
def put_timeline(episode_id: RowId, body: TimelineBody, user: CurrentUser, db: DbDep) -> dict:
    """Episode-timeline mode: every sampled frame inside a segment gets your vote for the segment's label
    (where the frame has a free slot or you voted it before). Segments must not overlap."""
    segments = [vote_service.Segment(s.start, s.end, s.label) for s in body.segments]
    return vote_service.apply_timeline(db, user.id, episode_id, segments)


@router.get("/{episode_id}/clip", response_model=ClipPublic, responses=errors(422), **_AS_IS)
def get_clip(
    episode_id: RowId, user: CurrentUser, db: DbDep, settings: SettingsDep,
    center: Annotated[int, Query(ge=0, le=MAX_ID, description="the step to play around"), PlainInt],
    seconds: Annotated[float, Query(gt=0, le=clip_service.SECONDS_MAX)] = clip_service.SECONDS_DEFAULT,
) -> dict:
    """The steps within +-seconds of `center` at the episode's recorded rate (`fps`), each with its image URL
    and its offset from the centre in seconds."""
    return clip_service.clip(db, settings, episode_id, center, seconds)


@router.get("/{episode_id}/steps/{step}/image", response_class=Response, responses={
    **file_response("image/png", "image/jpeg", description="the image"),
    304: {"description": "not modified (If-None-Match was its ETag)"}})
def step_image(episode_id: RowId, step: Annotated[int, Path(ge=0, le=MAX_ID), PlainInt], request: Request,
               _user: CurrentUser, db: DbDep, settings: SettingsDep) -> Response:
    """The image of one step of the episode (PNG or JPEG), from its episode store. An imported store never
    changes, so it is cached like a frame image."""
    etag = f'"ep{episode_id}-{step}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=31536000, immutable"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    data, media_type = clip_service.step_image(db, settings, episode_id, step)
    return Response(content=data, media_type=media_type, headers=headers)
