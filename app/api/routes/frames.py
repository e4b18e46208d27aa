"""Frames by id: details, the image, votes (cast, change, undo), skips."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, Response
from pydantic import BaseModel, Field

from app.api.deps import CurrentUser, DbDep, RowId, SettingsDep
from app.models import Frame, FrameReview, GoldLabel, Role
from app.schemas.common import errors, file_response
from app.schemas.frames import FrameDetail, SkipPublic, VotePublic
from app.services import images
from app.services import queue as queue_service
from app.services import stuck as stuck_service
from app.services import votes as vote_service
from app.services.errors import NotFound

# Every route: 401 without a login, 404 for a frame id that names none.
router = APIRouter(prefix="/api/frames", tags=["frames"], responses=errors(401, 404))
_AS_IS = {"response_model_exclude_unset": True}  # the services' dicts go out with exactly their keys
_WRITE = errors(403, 409, 413, 422)  # 403: CSRF or not one of the project's annotators; 409: the frame is full


class VoteBody(BaseModel):
    label: str = Field(max_length=16, description='one of the project\'s letters, or "unsure"')


# `?next=1`: the answer also carries the next frame, leased in the same transaction (one round trip a vote).
ThenNext = Annotated[
    bool, Query(alias="next", description="also answer with your next frame of the project (`next`: the "
                "payload of GET /api/projects/{project}/next, or null when nothing is left), leased in the same "
                "transaction")
]


def _vote_dict(result: vote_service.VoteResult) -> dict:
    return {
        "frame_id": result.frame_id,
        "label": result.label,
        "changed": result.changed,
        "n_votes": result.n_votes,
        "consensus": result.consensus,
    }


@router.get("/{frame_id}", response_model=FrameDetail, **_AS_IS)
def get_frame(frame_id: RowId, user: CurrentUser, db: DbDep) -> dict:
    """Votes count, distribution and consensus; researchers also see who voted what, the history, who skipped it
    and what researchers did to it (`actions`: reassign, lower_k, adjudicate, ...)."""
    out = queue_service.frame_detail(db, frame_id, user.id, with_voters=user.has_role(Role.researcher))
    if user.has_role(Role.researcher):
        with db.read() as session:
            out["skipped_by"] = stuck_service.skipped_by(session, frame_id)
            out["actions"] = stuck_service.frame_actions(session, frame_id)
            gold = session.get(GoldLabel, frame_id)
            out["gold"] = gold.label if gold else None  # researchers only: annotators are never told
            review = session.get(FrameReview, frame_id)
            out["review"] = ({"decision": review.decision, "comment": review.comment, "at": review.at.isoformat()}
                             if review else None)
    return out


@router.get("/{frame_id}/image", response_class=FileResponse,
            responses={**file_response("image/png", "image/jpeg", description="the image"),
                       304: {"description": "not modified (If-None-Match was its ETag)"}})
def frame_image(frame_id: RowId, request: Request, _user: CurrentUser, db: DbDep, settings: SettingsDep) -> Response:
    """The frame's image (PNG or JPEG). Content never changes, so it is cached; ETag is the content hash."""
    with db.read() as session:
        frame = session.get(Frame, frame_id)
    if frame is None:
        raise NotFound(f"no frame with id {frame_id}")
    etag = f'"{frame.image_hash}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=31536000, immutable"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    path = images.image_path(settings.frames_dir, frame.image_hash, frame.image_ext)
    if not path.is_file():
        raise NotFound(f"the image of frame {frame_id} is missing on the server")
    return FileResponse(path, media_type=images.EXTENSIONS[frame.image_ext], headers=headers)


@router.put("/{frame_id}/vote", response_model=VotePublic, responses=_WRITE, **_AS_IS)
def put_vote(frame_id: RowId, body: VoteBody, user: CurrentUser, db: DbDep, then_next: ThenNext = False) -> dict:
    """Cast or change your vote (a project letter or "unsure"). 409 when the frame already has its k votes.
    With `?next=1` the answer adds `next` (a refused vote leases nothing)."""
    if not then_next:
        return _vote_dict(vote_service.cast_vote(db, user.id, frame_id, body.label))
    result, following = queue_service.vote_then_next(db, user.id, frame_id, body.label)
    return {**_vote_dict(result), "next": following}


@router.delete("/{frame_id}/vote", response_model=VotePublic, responses=errors(403, 409), **_AS_IS)
def delete_vote(frame_id: RowId, user: CurrentUser, db: DbDep) -> dict:
    """Undo your vote on this frame."""
    return _vote_dict(vote_service.undo_vote(db, user.id, frame_id))


@router.post("/{frame_id}/skip", response_model=SkipPublic, responses=errors(403, 409, 422), **_AS_IS)
def skip(frame_id: RowId, user: CurrentUser, db: DbDep, then_next: ThenNext = False) -> dict:
    """Pass on this frame: the queue will not give it to you again (revisit it by id if you want).
    With `?next=1` the answer adds `next`, as for a vote."""
    if not then_next:
        vote_service.skip_frame(db, user.id, frame_id)
        return {"ok": True}
    return {"ok": True, "next": queue_service.skip_then_next(db, user.id, frame_id)}
