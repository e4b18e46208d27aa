"""Stuck frames: open frames that can no longer get their k votes from distinct annotators, and their remedies.

A frame needs k votes from distinct annotators. Annotators who skipped it are never handed it again, so with
k = 3 and three annotators a frame one of them skipped stays at 2 of 3 for ever. Such a frame is *stuck*: the
project's annotators who have neither voted nor skipped it are fewer than the votes it still needs.

The project's annotators are the active accounts that may label in it: with a list of who may label
(`Project.labellers`), those; otherwise every active annotator account, plus researchers and admins who have
voted in the project. Detection is a read on the project and review pages (never on the queue's hot path): only
frames someone of them skipped can be stuck while there are at least k of them, so it reads those frames only.

Remedies, each one write transaction holding the frame's lock (the same lock every vote takes):
- reassign: clear skips, so the queue hands the frame to those annotators again;
- lower k for that frame, with a recorded reason: it then needs only the votes it can get (never fewer than it
  has); its votes move into the slots 0..k-1 and the slots above go, so exactly-k holds for its own k;
- adjudicate it (app.services.votes.adjudicate).
Each is logged in `frame_action` with who, when and the details.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import and_, bindparam, delete, exists, or_, update
from sqlmodel import Session, select

from app.core.db import Database
from app.models import (
    Consensus,
    ConsensusStatus,
    Episode,
    Frame,
    FrameAction,
    FrameSlot,
    Lease,
    Project,
    Role,
    Skip,
    User,
    Vote,
)
from app.services.errors import Conflict, Invalid, NotFound
from app.services.votes import (
    FrameState,
    consensus_dict,
    effective_k,
    frame_k,
    load_state,
    record_action,
    refresh_consensus,
)

REASON_MAX = 500


def project_annotators(session: Session, project: Project) -> list[int]:
    """Ids of the active accounts that may label in the project (see the module docstring)."""
    if project.labellers is not None:
        return list(session.exec(
            select(User.id).where(User.is_active, User.id.in_(project.labellers or [-1]))).all())
    voted = exists().where(
        and_(Vote.user_id == User.id, exists().where(and_(Frame.id == Vote.frame_id, Frame.project_id == project.id)))
    )
    return list(
        session.exec(select(User.id).where(User.is_active, or_(User.role == Role.annotator.value, voted))).all()
    )


@dataclass(frozen=True)
class _Candidate:
    id: int
    episode_id: int
    index: int
    n_votes: int
    k: int


def _candidates(session: Session, project: Project, pool: list[int]) -> list[_Candidate]:
    """Open frames that may be stuck: all of them when the project has fewer annotators than k, else only the
    frames one of its annotators skipped (with at least k annotators, no other frame can be stuck)."""
    query = (
        select(Frame.id, Frame.episode_id, Frame.index, Frame.n_votes, Frame.k_override)
        .join(Consensus, Consensus.frame_id == Frame.id)
        .where(Frame.project_id == project.id, Consensus.status == ConsensusStatus.open.value)
        .order_by(Frame.seq)
    )
    if len(pool) >= project.k:
        skipped = select(Skip.frame_id).where(Skip.user_id.in_(bindparam("pool", expanding=True)))
        query = query.where(Frame.id.in_(skipped))
    rows = session.exec(query, params={"pool": pool or [-1]}).all()
    return [_Candidate(fid, eid, idx, n, effective_k(project.k, own)) for fid, eid, idx, n, own in rows]


def _by_frame(session: Session, model: type[Vote] | type[Skip], ids: list[int]) -> dict[int, list[tuple[int, str]]]:
    out: dict[int, list[tuple[int, str]]] = {}
    for start in range(0, len(ids), 2000):
        part = ids[start : start + 2000]
        for fid, uid, name in session.exec(
            select(model.frame_id, model.user_id, User.name).join(User, User.id == model.user_id)
            .where(model.frame_id.in_(part))
        ).all():
            out.setdefault(fid, []).append((uid, name))
    return out


def find_stuck(session: Session, project: Project, limit: int | None = None) -> dict[str, Any]:
    """The project's stuck frames, in episode order: `{annotators, k, total, frames: [...]}` (frames cut to
    `limit`; `total` counts them all). Each frame says how many votes it needs and who could still give them."""
    pool = project_annotators(session, project)
    members = set(pool)
    candidates = _candidates(session, project, pool)
    ids = [c.id for c in candidates]
    voters = _by_frame(session, Vote, ids)
    skippers = _by_frame(session, Skip, ids)
    stuck = []
    for c in candidates:
        voted = {uid for uid, _ in voters.get(c.id, [])}
        skipped = [(uid, name) for uid, name in skippers.get(c.id, []) if uid not in voted]
        available = len(members - voted - {uid for uid, _ in skipped})
        needed = c.k - c.n_votes
        if available < needed:
            stuck.append((c, voted, skipped, available, needed))
    total = len(stuck)
    shown = stuck if limit is None else stuck[:limit]
    episodes = {}
    if shown:
        episodes = {e.id: e.name for e in session.exec(
            select(Episode).where(Episode.id.in_({c.episode_id for c, *_ in shown}))).all()}
    frames = []
    for c, voted, skipped, available, needed in shown:
        skipped_members = [name for uid, name in skipped if uid in members]
        frames.append({
            "id": c.id, "image_url": f"/api/frames/{c.id}/image", "episode": episodes.get(c.episode_id, ""),
            "episode_id": c.episode_id, "index": c.index, "n_votes": c.n_votes, "k": c.k, "needed": needed,
            "available": available, "skipped_by": skipped_members,
            "why": _why(len(pool), needed, available, len(voted & members), skipped_members),
        })
    return {"annotators": len(pool), "k": project.k, "total": total, "frames": frames}


def _why(pool: int, needed: int, available: int, voted: int, skipped: list[str]) -> str:
    votes = "vote" if needed == 1 else "votes"
    parts = [f"needs {needed} more {votes}; of the project's {pool} annotators {voted} voted"]
    if skipped:
        parts.append(f"{len(skipped)} skipped it ({', '.join(skipped)})")
    parts.append(f"{available} can still vote" if available else "nobody is left to vote")
    return ", ".join(parts)


def stuck_count(session: Session, project: Project) -> int:
    return find_stuck(session, project, limit=0)["total"]


def left_out(session: Session, project: Project, counts: dict[str, int]) -> dict[str, int]:
    """Frames without a consensus label, and why: still waiting for votes, stuck, in review."""
    stuck = stuck_count(session, project)
    waiting = max(0, counts.get("open", 0) - stuck)
    review = counts.get("review", 0)
    return {"total": waiting + stuck + review, "waiting": waiting, "stuck": stuck, "review": review}


def _user_id(session: Session, name: str) -> int:
    uid = session.exec(select(User.id).where(User.name == name)).first()
    if uid is None:
        raise NotFound(f"no user named {name!r}")
    return uid


def reassign(db: Database, researcher_id: int, frame_id: int, user: str | None = None) -> dict[str, Any]:
    """Clear `user`'s skip of the frame (everyone's when None): the queue hands it to them again."""

    def tx(session: Session) -> dict[str, Any]:
        state = load_state(session, frame_id)
        query = select(Skip.user_id, User.name).join(User, User.id == Skip.user_id).where(Skip.frame_id == frame_id)
        if user is not None:
            query = query.where(Skip.user_id == _user_id(session, user))
        cleared = session.exec(query).all()
        if not cleared:
            who = f"{user} has not" if user is not None else "nobody has"
            raise Conflict(f"frame {frame_id}: {who} skipped it, so there is no skip to clear")
        session.execute(delete(Skip).where(Skip.frame_id == frame_id, Skip.user_id.in_([uid for uid, _ in cleared])))
        names = sorted(name for _, name in cleared)
        record_action(session, state, researcher_id, "reassign", {"cleared_skips": names})
        return {"frame_id": frame_id, "cleared_skips": names}

    return db.run_write(tx)


def lower_k(db: Database, researcher_id: int, frame_id: int, k: int, reason: str) -> dict[str, Any]:
    """Lower the frame's own k (at least its votes so far, at least 1, below its k now) and record why."""
    why = (reason or "").strip()
    if not why:
        raise Invalid("reason: say why this frame may have fewer votes than the project's k")
    if len(why) > REASON_MAX:
        raise Invalid(f"reason: at most {REASON_MAX} characters")

    def tx(session: Session) -> dict[str, Any]:
        state = load_state(session, frame_id)
        now_k = frame_k(state)
        if state.consensus is not None and state.consensus.adjudicated_label is not None:
            raise Conflict(f"frame {frame_id} is adjudicated: its k no longer matters")
        if not isinstance(k, int) or k < 1 or k >= now_k:
            raise Invalid(f"k: must be from 1 to {now_k - 1} (below this frame's k of {now_k}), not {k!r}")
        if k < len(state.votes):
            raise Conflict(f"k: frame {frame_id} has {len(state.votes)} votes already, so its k cannot be {k}")
        _shrink_slots(session, state, k)
        row = refresh_consensus(session, state)
        record_action(session, state, researcher_id, "lower_k", {"from": now_k, "to": k, "reason": why})
        return {"frame_id": frame_id, "k": k, "n_votes": len(state.votes),
                "consensus": consensus_dict(row, state.project)}

    return db.run_write(tx)


def _shrink_slots(session: Session, state: FrameState, k: int) -> None:
    """Votes into slots 0..k-1, then the slots (and any leases) above k go: the database's exactly-k holds for
    the frame's new k."""
    fid = state.frame.id
    taken = {v.slot for v in state.votes}
    free = iter(s for s in range(k) if s not in taken)
    session.execute(delete(Lease).where(Lease.frame_id == fid))
    state.leases = []
    for vote in state.votes:
        if vote.slot >= k:
            target = next(free)
            session.execute(update(Vote).where(Vote.frame_id == fid, Vote.user_id == vote.user_id).values(slot=target))
            vote.slot = target
    session.execute(delete(FrameSlot).where(FrameSlot.frame_id == fid, FrameSlot.slot >= k))
    session.execute(update(Frame).where(Frame.id == fid).values(k_override=k))
    state.frame.k_override = k


def skipped_by(session: Session, frame_id: int) -> list[str]:
    """Names of the annotators who skipped the frame (and have not voted it since)."""
    voted = exists().where(and_(Vote.frame_id == Skip.frame_id, Vote.user_id == Skip.user_id))
    return sorted(session.exec(
        select(User.name).join(Skip, Skip.user_id == User.id).where(Skip.frame_id == frame_id, ~voted)).all())


def frame_actions(session: Session, frame_id: int) -> list[dict[str, Any]]:
    rows = session.exec(
        select(FrameAction, User.name).join(User, User.id == FrameAction.user_id, isouter=True)
        .where(FrameAction.frame_id == frame_id).order_by(FrameAction.at, FrameAction.id)
    ).all()
    return [{"action": a.action, "user": name, "detail": a.detail, "at": a.at.isoformat()} for a, name in rows]
