"""Votes: cast, change, undo, skip, episode-timeline segments, adjudication; consensus kept in step.

Every change runs in one write transaction that first locks the frame row (`SELECT ... FOR UPDATE` on PostgreSQL;
SQLite's BEGIN IMMEDIATE already serialises writers), takes a free numbered slot, and recomputes the frame's
consensus from its votes. The database enforces exactly-k: a vote needs one of the frame's k slot rows (foreign key),
unique (frame, slot) and unique (frame, annotator).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import delete, or_
from sqlmodel import Session, select

from app.core.db import Database
from app.models import (
    Consensus,
    Frame,
    Lease,
    Project,
    Skip,
    User,
    Vote,
    VoteEvent,
    VoteMode,
    utcnow,
)
from app.services import consensus as consensus_rules
from app.services.errors import Conflict, Invalid, NotFound
from app.services.projects import check_label, letters


@dataclass(frozen=True)
class VoteResult:
    frame_id: int
    label: str | None  # None after an undo
    changed: bool
    n_votes: int
    consensus: dict[str, Any]


def lock_frame(session: Session, frame_id: int) -> Frame:
    frame = session.exec(select(Frame).where(Frame.id == frame_id).with_for_update()).first()
    if frame is None:
        raise NotFound(f"no frame with id {frame_id}")
    return frame


def free_slot(session: Session, frame: Frame, k: int, user_id: int, now: dt.datetime) -> int | None:
    """The slot this user may take: their own leased slot, else the lowest slot nobody votes or holds.

    Slots are 0..k-1: the frame's slot rows (the foreign key every vote needs) are kept equal to that range.
    """
    leases = session.exec(select(Lease).where(Lease.frame_id == frame.id)).all()
    for lease in leases:
        if lease.user_id == user_id:
            return lease.slot
    taken = set(session.exec(select(Vote.slot).where(Vote.frame_id == frame.id)).all())
    taken |= {lease.slot for lease in leases if lease.expires_at > now}
    return next((slot for slot in range(k) if slot not in taken), None)


def take_slot(session: Session, frame: Frame, k: int, user_id: int, now: dt.datetime) -> int | None:
    """free_slot, and the user's leases on the frame and any expired lease on that slot give way."""
    slot = free_slot(session, frame, k, user_id, now)
    if slot is not None:
        session.execute(
            delete(Lease).where(Lease.frame_id == frame.id, or_(Lease.slot == slot, Lease.user_id == user_id))
        )
    return slot


def refresh_consensus(session: Session, frame: Frame, project: Project) -> Consensus:
    """Recompute the frame's consensus and vote count from its vote rows (inside the caller's transaction)."""
    session.flush()
    labels = list(session.exec(select(Vote.label).where(Vote.frame_id == frame.id)).all())
    row = session.get(Consensus, frame.id)
    if row is None:
        row = Consensus(frame_id=frame.id, project_id=frame.project_id)
    res = consensus_rules.resolve(labels, project.k, row.adjudicated_label)
    row.status, row.label, row.method = res.status, res.label, res.method
    row.counts, row.n_votes, row.n_unsure = res.counts, res.n_votes, res.n_unsure
    row.updated_at = utcnow()
    frame.n_votes = len(labels)
    session.add(row)
    session.add(frame)
    return row


def consensus_dict(row: Consensus | None, project: Project) -> dict[str, Any]:
    if row is None:
        return {"status": "open", "label": None, "method": None, "counts": {}, "unsure": 0, "soft": {}}
    return {
        "status": row.status,
        "label": row.label,
        "method": row.method,
        "counts": row.counts,
        "unsure": row.n_unsure,
        "soft": consensus_rules.soft_labels(row.counts, letters(project)),
    }


def _event(session: Session, frame: Frame, user_id: int, old: str | None, new: str | None, mode: str, at) -> None:
    session.add(
        VoteEvent(project_id=frame.project_id, frame_id=frame.id, user_id=user_id, old_label=old, new_label=new,
                  mode=mode, at=at)
    )


def _apply(
    session: Session, frame: Frame, project: Project, user_id: int, label: str, mode: str, now: dt.datetime
) -> str:
    """Cast or change one vote; returns "new", "changed", "same" or "full"."""
    existing = session.exec(select(Vote).where(Vote.frame_id == frame.id, Vote.user_id == user_id)).first()
    if existing is not None:
        if existing.label == label:
            return "same"
        _event(session, frame, user_id, existing.label, label, mode, now)
        existing.label, existing.mode, existing.updated_at = label, mode, now
        session.add(existing)
        return "changed"
    slot = take_slot(session, frame, project.k, user_id, now)
    if slot is None:
        return "full"
    session.add(
        Vote(frame_id=frame.id, slot=slot, user_id=user_id, label=label, mode=mode, created_at=now, updated_at=now)
    )
    _event(session, frame, user_id, None, label, mode, now)
    return "new"


def cast_vote(db: Database, user_id: int, frame_id: int, label: str, mode: str = VoteMode.frame.value) -> VoteResult:
    """One vote per (annotator, frame): cast it, or change it (the change goes to the audit log)."""
    mode = VoteMode(mode).value

    def tx(session: Session) -> VoteResult:
        now = utcnow()
        frame = lock_frame(session, frame_id)
        project = session.get(Project, frame.project_id)
        value = check_label(project, label)
        outcome = _apply(session, frame, project, user_id, value, mode, now)
        if outcome == "full":
            raise Conflict(f"frame {frame_id} has all its {project.k} votes already")
        if outcome == "changed":
            session.execute(delete(Lease).where(Lease.frame_id == frame.id, Lease.user_id == user_id))
        row = refresh_consensus(session, frame, project)
        return VoteResult(frame.id, value, outcome != "same", frame.n_votes, consensus_dict(row, project))

    return db.run_write(tx)


def undo_vote(db: Database, user_id: int, frame_id: int) -> VoteResult:
    def tx(session: Session) -> VoteResult:
        now = utcnow()
        frame = lock_frame(session, frame_id)
        project = session.get(Project, frame.project_id)
        vote = session.exec(select(Vote).where(Vote.frame_id == frame.id, Vote.user_id == user_id)).first()
        if vote is None:
            raise NotFound(f"you have no vote on frame {frame_id}")
        _event(session, frame, user_id, vote.label, None, vote.mode, now)
        session.delete(vote)
        row = refresh_consensus(session, frame, project)
        return VoteResult(frame.id, None, True, frame.n_votes, consensus_dict(row, project))

    return db.run_write(tx)


def skip_frame(db: Database, user_id: int, frame_id: int) -> None:
    """Remember the skip (the queue gives the frame to someone else) and let go of the user's lease on it."""

    def tx(session: Session) -> None:
        frame = lock_frame(session, frame_id)
        if session.get(Skip, (user_id, frame.id)) is None:
            session.add(Skip(user_id=user_id, frame_id=frame.id))
        session.execute(delete(Lease).where(Lease.frame_id == frame.id, Lease.user_id == user_id))

    db.run_write(tx)


@dataclass(frozen=True)
class Segment:
    start: int  # first step index (inclusive)
    end: int  # last step index (inclusive)
    label: str


def apply_timeline(db: Database, user_id: int, episode_id: int, segments: Iterable[Segment]) -> dict[str, Any]:
    """Episode-timeline mode: every sampled frame inside a segment gets this user's vote for the segment's label,
    where the frame still has a free slot or the user already voted it (the vote is then changed)."""
    from app.models import Episode

    segs = sorted(segments, key=lambda s: s.start)
    if not segs:
        raise Invalid("segments: give at least one {start, end, label}")
    for i, seg in enumerate(segs):
        if seg.end < seg.start:
            raise Invalid(f"segments[{i}]: end {seg.end} is before start {seg.start}")
        if i and seg.start <= segs[i - 1].end:
            raise Invalid(f"segments: [{segs[i - 1].start}, {segs[i - 1].end}] and [{seg.start}, {seg.end}] overlap")

    def tx(session: Session) -> dict[str, Any]:
        now = utcnow()
        episode = session.get(Episode, episode_id)
        if episode is None:
            raise NotFound(f"no episode with id {episode_id}")
        project = session.get(Project, episode.project_id)
        labels = [check_label(project, seg.label) for seg in segs]
        # Lock in id order, so two timelines over the same frames cannot deadlock.
        frames = session.exec(
            select(Frame).where(Frame.episode_id == episode.id).order_by(Frame.id).with_for_update()
        ).all()
        by_index = sorted(frames, key=lambda f: f.index)
        outcome: dict[str, list[int]] = {"new": [], "changed": [], "same": [], "full": []}
        for seg, label in zip(segs, labels, strict=True):
            for frame in by_index:
                if seg.start <= frame.index <= seg.end:
                    result = _apply(session, frame, project, user_id, label, VoteMode.timeline.value, now)
                    outcome[result].append(frame.id)
                    if result == "changed":
                        session.execute(delete(Lease).where(Lease.frame_id == frame.id, Lease.user_id == user_id))
                    if result in ("new", "changed"):
                        refresh_consensus(session, frame, project)
        return {
            "voted": len(outcome["new"]),
            "changed": len(outcome["changed"]),
            "unchanged": len(outcome["same"]),
            "full": outcome["full"],
        }

    return db.run_write(tx)


def adjudicate(db: Database, researcher_id: int, frame_id: int, label: str | None) -> dict[str, Any]:
    """A researcher's decision for a frame (usually one in review); None withdraws it."""

    def tx(session: Session) -> dict[str, Any]:
        frame = lock_frame(session, frame_id)
        project = session.get(Project, frame.project_id)
        row = session.get(Consensus, frame.id) or Consensus(frame_id=frame.id, project_id=frame.project_id)
        if label is None:
            row.adjudicated_label, row.adjudicated_by, row.adjudicated_at = None, None, None
        else:
            value = check_label(project, label)
            if value == "unsure":
                raise Invalid("label: an adjudication must be one of the project's letters")
            row.adjudicated_label, row.adjudicated_by, row.adjudicated_at = value, researcher_id, utcnow()
        session.add(row)
        return consensus_dict(refresh_consensus(session, frame, project), project)

    return db.run_write(tx)


def recompute_project_consensus(db: Database, project_id: int) -> int:
    """Recompute every frame's consensus (after k changes). Returns the number of frames."""

    def tx(session: Session) -> int:
        project = session.get(Project, project_id)
        frames = session.exec(select(Frame).where(Frame.project_id == project_id).with_for_update()).all()
        for frame in frames:
            refresh_consensus(session, frame, project)
        return len(frames)

    return db.run_write(tx)


def consensus_mismatches(db: Database, project_id: int) -> list[int]:
    """Frames whose stored consensus or vote count differs from a recomputation from the votes table."""
    with db.read() as session:
        project = session.get(Project, project_id)
        votes: dict[int, list[str]] = {}
        for fid, label in session.exec(
            select(Vote.frame_id, Vote.label).join(Frame, Frame.id == Vote.frame_id).where(
                Frame.project_id == project_id
            )
        ).all():
            votes.setdefault(fid, []).append(label)
        rows = session.exec(
            select(Frame, Consensus).join(Consensus, Consensus.frame_id == Frame.id, isouter=True).where(
                Frame.project_id == project_id
            )
        ).all()
    bad = []
    for frame, row in rows:
        labels = votes.get(frame.id, [])
        expect = consensus_rules.resolve(labels, project.k, row.adjudicated_label if row else None)
        if (
            row is None
            or frame.n_votes != len(labels)
            or (row.status, row.label, row.method, row.counts, row.n_votes, row.n_unsure)
            != (expect.status, expect.label, expect.method, expect.counts, expect.n_votes, expect.n_unsure)
        ):
            bad.append(frame.id)
    return bad


def user_names(session: Session, ids: Iterable[int]) -> dict[int, User]:
    ids = sorted(set(ids))
    if not ids:
        return {}
    return {u.id: u for u in session.exec(select(User).where(User.id.in_(ids))).all()}
