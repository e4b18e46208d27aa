"""The labelling queue: which frame an annotator gets next, breadth-first, by uncertainty or by a committee's
disagreement, with a short lease.

`next_frame` hands out the frame with the fewest votes (then episode order) that the annotator has neither voted
nor skipped and that still has a slot free of votes and of other annotators' unexpired leases (with the project's
queue order "uncertainty" or "margin": the frame its suggester is least sure of first; "disagreement": the frame
the suggester's committee disagrees on most first, app.services.suggestions; frames without a suggestion, or
without a disagreement, come after those, breadth-first). It leases that slot to the annotator for
`LEASE_S` seconds (the lease row's primary key (frame, slot) keeps two annotators from holding the same slot);
asking again before voting returns the same frame. Votes and skips end the lease; leases expire.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import and_, bindparam, exists, func, text
from sqlmodel import Session, select

from app.core.db import Database
from app.core.prepared import Prepared
from app.models import (
    Consensus,
    Episode,
    Frame,
    Lease,
    Project,
    QueueOrder,
    Skip,
    Suggestion,
    User,
    Vote,
    VoteEvent,
    VoteMode,
    utcnow,
)
from app.services.errors import NotFound
from app.services.labels import check_may_label
from app.services.project_reads import read_project
from app.services.projects import get_project
from app.services.suggestions import for_annotator, queue_setting
from app.services.votes import (
    FrameRow,
    VoteResult,
    add_lease,
    cast_vote_in,
    consensus_dict,
    effective_k,
    load_state,
    skip_in,
    take_slot,
)

LEASE_S = 120
NEIGHBOURS = 3  # sampled frames each side, for the filmstrip


def image_url(frame_id: int) -> str:
    return f"/api/frames/{frame_id}/image"


# Built once with bind parameters, on the tables (not the ORM classes): building a statement, and the ORM's
# compile and load steps, cost more CPU than running the statement on this hot path.
_frame_t = Frame.__table__
_lease_t = Lease.__table__
_vote_t = Vote.__table__
_skip_t = Skip.__table__
_sugg_t = Suggestion.__table__
_OTHERS_LEASING = (
    select(func.count())
    .select_from(_lease_t)
    .where(
        _lease_t.c.frame_id == _frame_t.c.id,
        _lease_t.c.expires_at > bindparam("now", type_=_lease_t.c.expires_at.type),
        _lease_t.c.user_id != bindparam("user"),
    )
    .scalar_subquery()
)
_OPEN_TO_USER = (
    _frame_t.c.project_id == bindparam("project"),
    _frame_t.c.n_votes < bindparam("k"),
    ~exists().where(and_(_vote_t.c.frame_id == _frame_t.c.id, _vote_t.c.user_id == bindparam("user"))),
    ~exists().where(and_(_skip_t.c.frame_id == _frame_t.c.id, _skip_t.c.user_id == bindparam("user"))),
    # a frame's own k, where a researcher lowered it (never above the project's: the range above holds)
    _frame_t.c.n_votes + _OTHERS_LEASING < func.coalesce(_frame_t.c.k_override, bindparam("k")),
    _frame_t.c.id.not_in(bindparam("tried", expanding=True)),
)
_CANDIDATE = Prepared(
    select(_frame_t.c.id)
    .where(*_OPEN_TO_USER)
    .order_by(_frame_t.c.n_votes, _frame_t.c.seq)
    .limit(1)
    # PostgreSQL: frames another transaction is leasing or voting right now are passed over, not waited for.
    .with_for_update(skip_locked=True, of=_frame_t)
)
# Active learning: the most uncertain frame first (ix_suggestion_order), its votes finished before the next
# frame's start, so consensus labels arrive where the classifier needs them.
_CANDIDATE_UNCERTAIN = Prepared(
    select(_frame_t.c.id)
    .select_from(_sugg_t.join(_frame_t, _frame_t.c.id == _sugg_t.c.frame_id))
    .where(_sugg_t.c.project_id == bindparam("project"), _sugg_t.c.source == bindparam("source"), *_OPEN_TO_USER)
    .order_by(_sugg_t.c.uncertainty.desc(), _frame_t.c.n_votes.desc(), _frame_t.c.seq)
    .limit(1)
    .with_for_update(skip_locked=True, of=_frame_t)
)
# Query by committee: the frame the committee disagrees on most first (ix_suggestion_disagreement); frames whose
# suggester had no committee have no disagreement and are left to the breadth-first candidate.
_CANDIDATE_DISPUTED = Prepared(
    select(_frame_t.c.id)
    .select_from(_sugg_t.join(_frame_t, _frame_t.c.id == _sugg_t.c.frame_id))
    .where(_sugg_t.c.project_id == bindparam("project"), _sugg_t.c.source == bindparam("source"),
           _sugg_t.c.disagreement.is_not(None), *_OPEN_TO_USER)
    .order_by(_sugg_t.c.disagreement.desc(), _frame_t.c.n_votes.desc(), _frame_t.c.seq)
    .limit(1)
    .with_for_update(skip_locked=True, of=_frame_t)
)
_MY_LEASES = Prepared(
    select(_lease_t.c.frame_id, _lease_t.c.expires_at)
    .where(_lease_t.c.user_id == bindparam("user"), _lease_t.c.project_id == bindparam("project"))
    .order_by(_lease_t.c.expires_at)
)
_EXTEND_LEASE = Prepared(
    _lease_t.update()
    .where(_lease_t.c.frame_id == bindparam("f"), _lease_t.c.user_id == bindparam("u"))
    .values(expires_at=bindparam("until", type_=_lease_t.c.expires_at.type))
)
_DROP_LEASE = Prepared(
    _lease_t.delete().where(_lease_t.c.frame_id == bindparam("f"), _lease_t.c.user_id == bindparam("u"))
)
_MY_VOTES_AMONG = Prepared(
    select(_vote_t.c.frame_id, _vote_t.c.label).where(
        _vote_t.c.user_id == bindparam("user"), _vote_t.c.frame_id.in_(bindparam("frames", expanding=True)))
)


def _candidate(session: Session, project: Project, user_id: int, now: dt.datetime, tried: list[int]) -> int | None:
    params = {"project": project.id, "k": project.k, "user": user_id, "now": now, "tried": tried or [-1]}
    setting = queue_setting(session, project.id)
    if setting is not None and setting.queue_order != QueueOrder.breadth_first.value:
        stmt = _CANDIDATE_DISPUTED if setting.queue_order == QueueOrder.disagreement.value else _CANDIDATE_UNCERTAIN
        found = stmt.run(session, {**params, "source": setting.source}).scalar()
        if found is not None:
            return found
    return _CANDIDATE.run(session, params).scalar()


def next_frame(
    db: Database, user_id: int, project_name: str, lease_s: int = LEASE_S, *, with_progress: bool = False
) -> dict[str, Any] | None:
    """The next frame for this annotator (a dict for the API), or None when nothing is left for them.
    `with_progress` adds the annotator's progress (counted inside the same transaction)."""

    def tx(session: Session) -> dict[str, Any] | None:
        db.without_flush_wait(session)  # it writes only a lease (a vote goes through vote_then_next)
        project = read_project(session, project_name)
        check_may_label(project, user_id)
        return lease_next(db, session, project, user_id, lease_s, with_progress=with_progress)

    return db.run_write(tx)


def lease_next(
    db: Database, session: Session, project: Project, user_id: int, lease_s: int = LEASE_S, *,
    with_progress: bool = False,
) -> dict[str, Any] | None:
    """`next_frame` inside the caller's write transaction (a vote or a skip may come first in the same one)."""
    now = utcnow()
    expires = now + dt.timedelta(seconds=lease_s)

    def _payload(frame: FrameRow) -> dict[str, Any]:
        out = frame_payload(db, session, frame, project, user_id, lease_expires_at=expires)
        if with_progress:
            out["progress"] = progress_in(session, project, user_id)
        return out

    session.flush()  # anything an ORM caller left pending must be seen by the queries below (usually nothing)
    for frame_id, until in _MY_LEASES.run(session, {"user": user_id, "project": project.id}).all():
        if until > now:
            state = load_state(session, frame_id, project)
            _EXTEND_LEASE.run(session, {"f": frame_id, "u": user_id, "until": expires})
            return _payload(state.frame)
        _DROP_LEASE.run(session, {"f": frame_id, "u": user_id})
    tried: list[int] = []
    for _ in range(20):
        frame_id = _candidate(session, project, user_id, now, tried)
        if frame_id is None:
            return None
        state = load_state(session, frame_id, project)
        slot = take_slot(session, state, user_id, now)
        if slot is None:  # filled between the query and the lock
            tried.append(frame_id)
            continue
        add_lease(session, state, user_id, slot, expires)
        return _payload(state.frame)
    return None


def vote_then_next(
    db: Database, user_id: int, frame_id: int, label: str, lease_s: int = LEASE_S
) -> tuple[VoteResult, dict[str, Any] | None]:
    """Cast or change a vote and lease the annotator's next frame of the same project, in ONE transaction (one
    round trip for the labelling page). The vote's rules are `cast_vote`'s; a refused vote (409, 422) leases
    nothing, since the whole transaction rolls back."""

    def tx(session: Session) -> tuple[VoteResult, dict[str, Any] | None]:
        result, state = cast_vote_in(session, user_id, frame_id, label, VoteMode.frame.value)
        return result, lease_next(db, session, state.project, user_id, lease_s, with_progress=True)

    return db.run_write(tx)


def skip_then_next(db: Database, user_id: int, frame_id: int, lease_s: int = LEASE_S) -> dict[str, Any] | None:
    """`skip_frame` and the next frame in one transaction."""

    def tx(session: Session) -> dict[str, Any] | None:
        state = skip_in(session, user_id, frame_id)
        return lease_next(db, session, state.project, user_id, lease_s, with_progress=True)

    return db.run_write(tx)


def episode_frames(db: Database, session: Session, episode_id: int) -> tuple[dict[str, Any], list[tuple[int, int]]]:
    """An episode's facts and its sampled frames [(frame id, step index)] in step order. Both never change once
    imported, so they are cached per database (the hot path of `next`)."""
    cache = db.cache.setdefault("episode_frames", {})
    hit = cache.get(episode_id)
    if hit is None:
        episode = session.get(Episode, episode_id)
        frames = session.exec(
            select(Frame.id, Frame.index).where(Frame.episode_id == episode_id).order_by(Frame.index)
        ).all()
        info = {"id": episode.id, "name": episode.name, "position": episode.position, "length": episode.length}
        hit = cache[episode_id] = (info, [(fid, idx) for fid, idx in frames])
        if len(cache) > 20_000:
            cache.clear()
    return hit


def frame_payload(
    db: Database,
    session: Session,
    frame: Frame | FrameRow,
    project: Project,
    user_id: int,
    *,
    lease_expires_at: dt.datetime | None = None,
) -> dict[str, Any]:
    """What the labelling page needs: the frame, its episode, the filmstrip neighbours and the caller's votes."""
    episode, around = episode_frames(db, session, frame.episode_id)
    pos = next(i for i, (fid, _) in enumerate(around) if fid == frame.id)
    window = around[max(0, pos - NEIGHBOURS) : pos + NEIGHBOURS + 1]
    my_votes = dict(
        _MY_VOTES_AMONG.run(session, {"user": user_id, "frames": [fid for fid, _ in window]}).all()
    )
    suggestion, after_vote = for_annotator(session, project, frame.id, my_votes.get(frame.id))
    return {
        "id": frame.id,
        "project": project.name,
        "image_url": image_url(frame.id),
        "episode": dict(episode),
        "index": frame.index,
        "position": pos,  # among the episode's sampled frames
        "n_frames_in_episode": len(around),
        "width": frame.width,
        "height": frame.height,
        "my_vote": my_votes.get(frame.id),
        "neighbours": [
            {"id": fid, "index": idx, "image_url": image_url(fid), "my_vote": my_votes.get(fid), "current": fid == frame.id}
            for fid, idx in window
        ],
        "lease_expires_at": lease_expires_at.isoformat() if lease_expires_at else None,
        # a machine label, never a vote: before the vote or only after it, as the project decides
        "suggestion": suggestion,
        "suggestion_after_vote": after_vote,  # the page may ask for it (GET /api/frames/{id}/suggestion) after voting
    }


def progress(db: Database, user_id: int, project_name: str) -> dict[str, Any]:
    """Done today (UTC) and in all, frames still open to this annotator, frames skipped."""
    with db.read() as session:
        return progress_in(session, get_project(session, project_name), user_id)


# Each count is driven by the annotator's own rows (EXISTS on the frame), and "remaining" is the project's open
# frames (a covering-index count) minus the ones this annotator voted or skipped: written as joins, SQLite's
# planner scanned every frame of the project instead, ~20 ms a call at 20,000 frames on this machine. Frames whose
# k a researcher lowered are few: the second count reads only them (the partial covering index ix_frame_lowered).
_PROGRESS = Prepared(text(
    """
    SELECT
      (SELECT count(*) FROM vote v WHERE v.user_id = :user
         AND EXISTS (SELECT 1 FROM frame f WHERE f.id = v.frame_id AND f.project_id = :project)),
      (SELECT count(*) FROM vote v WHERE v.user_id = :user AND v.created_at >= :today
         AND EXISTS (SELECT 1 FROM frame f WHERE f.id = v.frame_id AND f.project_id = :project)),
      (SELECT count(*) FROM frame f WHERE f.project_id = :project AND f.n_votes < :k)
      - (SELECT count(*) FROM frame f WHERE f.k_override IS NOT NULL AND f.project_id = :project
           AND f.n_votes >= f.k_override AND f.n_votes < :k)
      - (SELECT count(*) FROM vote v WHERE v.user_id = :user
           AND EXISTS (SELECT 1 FROM frame f WHERE f.id = v.frame_id AND f.project_id = :project AND f.n_votes < COALESCE(f.k_override, :k)))
      - (SELECT count(*) FROM skip s WHERE s.user_id = :user
           AND EXISTS (SELECT 1 FROM frame f WHERE f.id = s.frame_id AND f.project_id = :project AND f.n_votes < COALESCE(f.k_override, :k))
           AND NOT EXISTS (SELECT 1 FROM vote v WHERE v.frame_id = s.frame_id AND v.user_id = :user)),
      (SELECT count(*) FROM skip s WHERE s.user_id = :user
         AND EXISTS (SELECT 1 FROM frame f WHERE f.id = s.frame_id AND f.project_id = :project))
    """
).bindparams(bindparam("today", type_=Vote.__table__.c.created_at.type)))


def progress_in(session: Session, project: Project, user_id: int) -> dict[str, Any]:
    """`progress` inside the caller's session (one query)."""
    today = utcnow().replace(hour=0, minute=0, second=0, microsecond=0)
    done, done_today, remaining, skipped = _PROGRESS.run(
        session, {"user": user_id, "project": project.id, "k": project.k, "today": today}
    ).one()
    return {"done_today": done_today, "done": done, "remaining": remaining, "skipped": skipped}


def frame_detail(db: Database, frame_id: int, user_id: int, *, with_voters: bool) -> dict[str, Any]:
    """GET /api/frames/{id}: votes count, distribution, consensus; voter names and history for researchers."""
    with db.read() as session:
        frame = session.get(Frame, frame_id)
        if frame is None:
            raise NotFound(f"no frame with id {frame_id}")
        project = session.get(Project, frame.project_id)
        out = frame_payload(db, session, frame, project, user_id)
        row = session.get(Consensus, frame.id)
        out["k"] = effective_k(project.k, frame.k_override)
        out["n_votes"] = frame.n_votes
        out["consensus"] = consensus_dict(row, project)
        if with_voters:
            votes = session.exec(
                select(Vote, User).join(User, User.id == Vote.user_id).where(Vote.frame_id == frame.id).order_by(Vote.slot)
            ).all()
            out["votes"] = [
                {"user": u.name, "simulated": u.is_simulated, "label": v.label, "mode": v.mode, "slot": v.slot,
                 "at": v.updated_at.isoformat()}
                for v, u in votes
            ]
            events = session.exec(
                select(VoteEvent, User).join(User, User.id == VoteEvent.user_id).where(VoteEvent.frame_id == frame.id)
                .order_by(VoteEvent.at, VoteEvent.id)
            ).all()
            out["history"] = [
                {"user": u.name, "old": e.old_label, "new": e.new_label, "mode": e.mode, "at": e.at.isoformat()}
                for e, u in events
            ]
            out["phase"] = frame.phase  # the oracle: never for annotators
            out["pick_reason"] = frame.pick_reason
            if row is not None and row.adjudicated_by is not None:
                adj = session.get(User, row.adjudicated_by)
                out["consensus"]["adjudicated_by"] = adj.name if adj else None
    return out
