"""Frames by id: details, the image, votes (cast, change, undo), skips."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, Response
from pydantic import BaseModel, Field
from sqlalchemy import bindparam
from sqlmodel import select
from starlette.concurrency import run_in_threadpool

from app.api.deps import CurrentUser, DbDep, RowId, SettingsDep
from app.core.db import Database
from app.core.files import read_if_cached
from app.models import Frame, FrameReview, GoldLabel, Role
from app.schemas.common import as_declared, errors, file_response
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


IMAGE_REFS_MAX = 200_000  # cached frame -> image references per process (about 100 bytes each)


def _image_ref(db: Database, frame_id: int) -> tuple[str, str] | None:
    """(hash, extension) of a frame's image. A frame's image never changes and frames are never deleted, so the
    answers are kept per database, and a miss loads the whole episode's frames at once (the queue hands frames
    out in episode order, and another server process may have leased them): the image route then needs no
    query for most frames."""
    refs = db.cache.setdefault("frame_images", {})
    ref = refs.get(frame_id)
    if ref is None:
        with db.read() as session:
            rows = session.execute(_EPISODE_IMAGE_REFS, {"id": frame_id}).all()
        if len(refs) + len(rows) > IMAGE_REFS_MAX:
            refs.clear()
        for fid, image_hash, ext in rows:
            refs[fid] = (image_hash, ext)
        ref = refs.get(frame_id)
    return ref


_EPISODE_IMAGE_REFS = select(Frame.id, Frame.image_hash, Frame.image_ext).where(
    Frame.episode_id == select(Frame.episode_id).where(Frame.id == bindparam("id")).scalar_subquery()
)


@router.get("/{frame_id}/image", response_class=FileResponse,
            responses={**file_response("image/png", "image/jpeg", description="the image"),
                       304: {"description": "not modified (If-None-Match was its ETag)"}})
async def frame_image(frame_id: RowId, request: Request, _user: CurrentUser, db: DbDep,
                      settings: SettingsDep) -> Response:
    """The frame's image (PNG or JPEG). Content never changes, so it is cached; ETag is the content hash.

    On the event loop for a frame this process has served before (no query); the path is built only from the
    stored hash and extension (app.services.images.image_path checks both), never from the request."""
    ref = db.cache.get("frame_images", {}).get(frame_id) or await run_in_threadpool(_image_ref, db, frame_id)
    if ref is None:
        raise NotFound(f"no frame with id {frame_id}")
    image_hash, ext = ref
    etag = f'"{image_hash}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=31536000, immutable"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    path = images.image_path(settings.frames_dir, image_hash, ext)
    try:  # frames are small (tens of KB): read on the loop from the page cache, else once in the thread pool
        data = read_if_cached(path)
        if data is None:
            data = await run_in_threadpool(path.read_bytes)
    except OSError:
        raise NotFound(f"the image of frame {frame_id} is missing on the server") from None
    return Response(data, media_type=images.EXTENSIONS[ext], headers=headers)


@router.put("/{frame_id}/vote", response_model=VotePublic, responses=_WRITE, **_AS_IS)
def put_vote(frame_id: RowId, body: VoteBody, user: CurrentUser, db: DbDep,
             then_next: ThenNext = False) -> Response:
    """Cast or change your vote (a project letter or "unsure"). 409 when the frame already has its k votes.
    With `?next=1` the answer adds `next` (a refused vote leases nothing)."""
    if not then_next:
        return as_declared(_vote_dict(vote_service.cast_vote(db, user.id, frame_id, body.label)))
    result, following = queue_service.vote_then_next(db, user.id, frame_id, body.label)
    return as_declared({**_vote_dict(result), "next": following})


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
