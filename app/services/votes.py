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

from sqlalchemy import bindparam, or_
from sqlmodel import Session, select

from app.core.db import Database
from app.core.prepared import Prepared
from app.models import (
    Consensus,
    Episode,
    Frame,
    FrameAction,
    Lease,
    Project,
    Skip,
    Vote,
    VoteEvent,
    VoteMode,
    utcnow,
)
from app.services import consensus as consensus_rules
from app.services.errors import Conflict, Invalid, NotFound
from app.services.labels import check_label, check_may_label, letters
from app.services.project_reads import read_project_by_id


@dataclass(frozen=True)
class VoteResult:
    frame_id: int
    label: str | None  # None after an undo
    changed: bool
    n_votes: int
    consensus: dict[str, Any]


# The hot path runs plain SQL statements on the tables (built once, with bind parameters) and keeps the rows in
# small dataclasses: the ORM's unit of work and result loading cost more CPU than the statements themselves, and a
# session with nothing pending never flushes.
_frame_t = Frame.__table__
_vote_t = Vote.__table__
_lease_t = Lease.__table__
_cons_t = Consensus.__table__
_event_t = VoteEvent.__table__
_skip_t = Skip.__table__


@dataclass
class FrameRow:
    id: int
    project_id: int
    episode_id: int
    index: int
    width: int
    height: int
    n_votes: int
    k_override: int | None = None  # a lowered k for this frame (None: the project's)


@dataclass
class VoteRow:
    user_id: int
    slot: int
    label: str
    mode: str


@dataclass
class LeaseRow:
    user_id: int
    slot: int
    expires_at: dt.datetime


@dataclass
class ConsensusRow:
    status: str
    label: str | None
    method: str | None
    counts: dict[str, Any]
    n_votes: int
    n_unsure: int
    adjudicated_label: str | None
    adjudicated_by: int | None
    adjudicated_at: dt.datetime | None
    review_decision: str | None = None  # "accepted" / "rejected" by a reviewer (app.services.quality)


_CONSENSUS_COLS = [c.name for c in (
    _cons_t.c.status, _cons_t.c.label, _cons_t.c.method, _cons_t.c.counts, _cons_t.c.n_votes, _cons_t.c.n_unsure,
    _cons_t.c.adjudicated_label, _cons_t.c.adjudicated_by, _cons_t.c.adjudicated_at, _cons_t.c.review_decision,
)]


@dataclass
class FrameState:
    """A locked frame with everything a vote change reads: read once, changed in memory and in the DB together."""

    frame: FrameRow
    project: Project
    consensus: ConsensusRow | None
    votes: list[VoteRow]
    leases: list[LeaseRow]


_LOCK_FRAME = Prepared(
    select(
        _frame_t.c.id, _frame_t.c.project_id, _frame_t.c.episode_id, _frame_t.c.index, _frame_t.c.width,
        _frame_t.c.height, _frame_t.c.n_votes, _frame_t.c.k_override, _cons_t.c.frame_id.label("has_consensus"),
        *[_cons_t.c[name].label(f"c_{name}") for name in _CONSENSUS_COLS],
    )
    .select_from(_frame_t.outerjoin(_cons_t, _cons_t.c.frame_id == _frame_t.c.id))
    .where(_frame_t.c.id == bindparam("frame"))
    .with_for_update(of=_frame_t)
)
_FRAME_VOTES = Prepared(
    select(_vote_t.c.user_id, _vote_t.c.slot, _vote_t.c.label, _vote_t.c.mode).where(
        _vote_t.c.frame_id == bindparam("frame"))
)
_FRAME_LEASES = Prepared(
    select(_lease_t.c.user_id, _lease_t.c.slot, _lease_t.c.expires_at).where(_lease_t.c.frame_id == bindparam("frame"))
)
_INSERT_VOTE = Prepared(_vote_t.insert())
_CHANGE_VOTE = Prepared(
    _vote_t.update()
    .where(_vote_t.c.frame_id == bindparam("f"), _vote_t.c.user_id == bindparam("u"))
    .values(label=bindparam("new_label"), mode=bindparam("new_mode"),
            updated_at=bindparam("at", type_=_vote_t.c.updated_at.type))
)
_DELETE_VOTE = Prepared(
    _vote_t.delete().where(_vote_t.c.frame_id == bindparam("f"), _vote_t.c.user_id == bindparam("u"))
)
_INSERT_EVENT = Prepared(_event_t.insert())
_INSERT_LEASE = Prepared(_lease_t.insert())
_DELETE_MY_LEASE = Prepared(
    _lease_t.delete().where(_lease_t.c.frame_id == bindparam("f"), _lease_t.c.user_id == bindparam("u"))
)
_DELETE_MY_LEASE_OR_SLOT = Prepared(
    _lease_t.delete().where(
        _lease_t.c.frame_id == bindparam("f"),
        or_(_lease_t.c.user_id == bindparam("u"), _lease_t.c.slot == bindparam("s")),
    )
)
_UPDATE_CONSENSUS = Prepared(
    _cons_t.update()
    .where(_cons_t.c.frame_id == bindparam("f"))
    .values(
        **{name: bindparam(f"v_{name}", type_=_cons_t.c[name].type) for name in _CONSENSUS_COLS},
        updated_at=bindparam("v_updated_at", type_=_cons_t.c.updated_at.type),
    )
)
_INSERT_CONSENSUS = Prepared(_cons_t.insert())
_SET_FRAME_VOTES = Prepared(
    _frame_t.update().where(_frame_t.c.id == bindparam("f")).values(n_votes=bindparam("n"))
)
_HAS_SKIP = Prepared(
    select(_skip_t.c.user_id).where(_skip_t.c.user_id == bindparam("u"), _skip_t.c.frame_id == bindparam("f"))
)
_INSERT_SKIP = Prepared(_skip_t.insert())


def load_state(session: Session, frame_id: int, project: Project | None = None) -> FrameState:
    """Lock the frame row (PostgreSQL; SQLite's BEGIN IMMEDIATE already excludes other writers) and read its
    project, consensus, votes and leases. Every change of a frame's votes or leases holds this lock."""
    params = {"frame": frame_id}
    row = _LOCK_FRAME.run(session, params).first()
    if row is None:
        raise NotFound(f"no frame with id {frame_id}")
    frame = FrameRow(*row[:8])  # the columns of _LOCK_FRAME in order: the frame's, then the consensus's
    cons = ConsensusRow(*row[9:]) if row[8] is not None else None
    if project is None or project.id != frame.project_id:
        project = read_project_by_id(session, frame.project_id)
    votes = [VoteRow(*r) for r in _FRAME_VOTES.run(session, params)]
    leases = [LeaseRow(*r) for r in _FRAME_LEASES.run(session, params)]
    return FrameState(frame, project, cons, votes, leases)


def effective_k(project_k: int, k_override: int | None) -> int:
    """The votes a frame needs: the project's k, or less where a researcher lowered it for that frame."""
    return project_k if k_override is None else min(project_k, k_override)


def frame_k(state: FrameState) -> int:
    return effective_k(state.project.k, state.frame.k_override)


def free_slot(state: FrameState, user_id: int, now: dt.datetime) -> int | None:
    """The slot this user may take: their own leased slot, else the lowest slot nobody votes or holds.

    Slots are 0..k-1 of the frame's own k: its slot rows (the foreign key every vote needs) are that range.
    """
    for lease in state.leases:
        if lease.user_id == user_id:
            return lease.slot
    taken = {v.slot for v in state.votes} | {lease.slot for lease in state.leases if lease.expires_at > now}
    return next((slot for slot in range(frame_k(state)) if slot not in taken), None)


def take_slot(session: Session, state: FrameState, user_id: int, now: dt.datetime) -> int | None:
    """free_slot; the user's leases on the frame and an expired lease on that slot give way."""
    slot = free_slot(state, user_id, now)
    if slot is not None:
        release(session, state, user_id, slot)
    return slot


def release(session: Session, state: FrameState, user_id: int, slot: int | None = None) -> None:
    """Drop the user's lease on the frame (and any lease on `slot`), if there is one."""
    gone = [x for x in state.leases if x.user_id == user_id or x.slot == slot]
    if gone:
        if slot is None:
            _DELETE_MY_LEASE.run(session, {"f": state.frame.id, "u": user_id})
        else:
            _DELETE_MY_LEASE_OR_SLOT.run(session, {"f": state.frame.id, "u": user_id, "s": slot})
        state.leases = [x for x in state.leases if x not in gone]


def add_lease(session: Session, state: FrameState, user_id: int, slot: int, expires_at: dt.datetime) -> None:
    _INSERT_LEASE.run(session, {"frame_id": state.frame.id, "slot": slot, "user_id": user_id,
                                "project_id": state.frame.project_id, "expires_at": expires_at})
    state.leases.append(LeaseRow(user_id, slot, expires_at))


def refresh_consensus(session: Session, state: FrameState) -> ConsensusRow:
    """Recompute the frame's consensus and vote count from its votes (inside the caller's transaction)."""
    frame, project = state.frame, state.project
    row = state.consensus
    adjudicated = row.adjudicated_label if row is not None else None
    rejected = row is not None and row.review_decision == "rejected"
    res = consensus_rules.resolve([v.label for v in state.votes], frame_k(state), adjudicated,
                                  project.consensus_rule, project.min_share, rejected)
    now = utcnow()
    if row is None:
        row = state.consensus = ConsensusRow(res.status, res.label, res.method, res.counts, res.n_votes, res.n_unsure,
                                             None, None, None, None)
        _INSERT_CONSENSUS.run(session, {"frame_id": frame.id, "project_id": frame.project_id, "updated_at": now,
                                        **{name: getattr(row, name) for name in _CONSENSUS_COLS}})
    else:
        row.status, row.label, row.method = res.status, res.label, res.method
        row.counts, row.n_votes, row.n_unsure = res.counts, res.n_votes, res.n_unsure
        _UPDATE_CONSENSUS.run(session, {"f": frame.id, "v_updated_at": now,
                                        **{f"v_{name}": getattr(row, name) for name in _CONSENSUS_COLS}})
    if frame.n_votes != len(state.votes):
        frame.n_votes = len(state.votes)
        _SET_FRAME_VOTES.run(session, {"f": frame.id, "n": frame.n_votes})
    return row


def consensus_dict(row: Consensus | ConsensusRow | None, project: Project) -> dict[str, Any]:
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


def _event(session: Session, frame: FrameRow, user_id: int, old: str | None, new: str | None, mode: str, at) -> None:
    _INSERT_EVENT.run(session, {"project_id": frame.project_id, "frame_id": frame.id, "user_id": user_id,
                                "old_label": old, "new_label": new, "mode": mode, "at": at})


def _apply(session: Session, state: FrameState, user_id: int, label: str, mode: str, now: dt.datetime) -> str:
    """Cast or change one vote; returns "new", "changed", "same" or "full"."""
    frame = state.frame
    existing = next((v for v in state.votes if v.user_id == user_id), None)
    if existing is not None:
        if existing.label == label:
            return "same"
        _event(session, frame, user_id, existing.label, label, mode, now)
        _CHANGE_VOTE.run(session, {"f": frame.id, "u": user_id, "new_label": label, "new_mode": mode, "at": now})
        existing.label, existing.mode = label, mode
        release(session, state, user_id)
        return "changed"
    slot = take_slot(session, state, user_id, now)
    if slot is None:
        return "full"
    _INSERT_VOTE.run(session, {"frame_id": frame.id, "slot": slot, "user_id": user_id, "label": label, "mode": mode,
                               "created_at": now, "updated_at": now})
    state.votes.append(VoteRow(user_id, slot, label, mode))
    _event(session, frame, user_id, None, label, mode, now)
    return "new"


def cast_vote(db: Database, user_id: int, frame_id: int, label: str, mode: str = VoteMode.frame.value) -> VoteResult:
    """One vote per (annotator, frame): cast it, or change it (the change goes to the audit log)."""
    return db.run_write(lambda session: cast_vote_in(session, user_id, frame_id, label, mode)[0])


def cast_vote_in(
    session: Session, user_id: int, frame_id: int, label: str, mode: str = VoteMode.frame.value
) -> tuple[VoteResult, FrameState]:
    """`cast_vote` inside the caller's write transaction; also returns the locked frame's state."""
    mode = VoteMode(mode).value
    now = utcnow()
    state = load_state(session, frame_id)
    check_may_label(state.project, user_id)
    value = check_label(state.project, label)
    outcome = _apply(session, state, user_id, value, mode, now)
    if outcome == "full":
        raise Conflict(f"frame {frame_id} has all its {frame_k(state)} votes already")
    row = refresh_consensus(session, state) if outcome != "same" else state.consensus
    result = VoteResult(frame_id, value, outcome != "same", len(state.votes), consensus_dict(row, state.project))
    return result, state


def undo_vote(db: Database, user_id: int, frame_id: int) -> VoteResult:
    def tx(session: Session) -> VoteResult:
        now = utcnow()
        state = load_state(session, frame_id)
        vote = next((v for v in state.votes if v.user_id == user_id), None)
        if vote is None:
            raise NotFound(f"you have no vote on frame {frame_id}")
        _event(session, state.frame, user_id, vote.label, None, vote.mode, now)
        _DELETE_VOTE.run(session, {"f": frame_id, "u": user_id})
        state.votes.remove(vote)
        row = refresh_consensus(session, state)
        return VoteResult(frame_id, None, True, len(state.votes), consensus_dict(row, state.project))

    return db.run_write(tx)


def skip_frame(db: Database, user_id: int, frame_id: int) -> None:
    """Remember the skip (the queue gives the frame to someone else) and let go of the user's lease on it."""
    db.run_write(lambda session: skip_in(session, user_id, frame_id))


def skip_in(session: Session, user_id: int, frame_id: int) -> FrameState:
    """`skip_frame` inside the caller's write transaction."""
    state = load_state(session, frame_id)
    check_may_label(state.project, user_id)
    if _HAS_SKIP.run(session, {"u": user_id, "f": frame_id}).first() is None:
        _INSERT_SKIP.run(session, {"user_id": user_id, "frame_id": frame_id, "at": utcnow()})
    release(session, state, user_id)
    return state


@dataclass(frozen=True)
class Segment:
    start: int  # first step index (inclusive)
    end: int  # last step index (inclusive)
    label: str


def apply_timeline(db: Database, user_id: int, episode_id: int, segments: Iterable[Segment]) -> dict[str, Any]:
    """Episode-timeline mode: every sampled frame inside a segment gets this user's vote for the segment's label,
    where the frame still has a free slot or the user already voted it (the vote is then changed)."""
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
        check_may_label(project, user_id)
        labels = [check_label(project, seg.label) for seg in segs]
        # Lock in id order, so two timelines over the same frames cannot deadlock.
        frame_ids = session.exec(
            select(Frame.id).where(Frame.episode_id == episode.id).order_by(Frame.id).with_for_update()
        ).all()
        states = sorted((load_state(session, fid, project) for fid in frame_ids), key=lambda st: st.frame.index)
        outcome: dict[str, list[int]] = {"new": [], "changed": [], "same": [], "full": []}
        for seg, label in zip(segs, labels, strict=True):
            for state in states:
                if seg.start <= state.frame.index <= seg.end:
                    result = _apply(session, state, user_id, label, VoteMode.timeline.value, now)
                    outcome[result].append(state.frame.id)
                    if result in ("new", "changed"):
                        refresh_consensus(session, state)
        return {
            "voted": len(outcome["new"]),
            "changed": len(outcome["changed"]),
            "unchanged": len(outcome["same"]),
            "full": outcome["full"],
        }

    return db.run_write(tx)


def record_action(session: Session, state: FrameState, user_id: int | None, action: str,
                  detail: dict[str, Any]) -> None:
    """One row of `frame_action` (what a researcher did to the frame), in the caller's transaction."""
    session.add(FrameAction(project_id=state.frame.project_id, frame_id=state.frame.id, user_id=user_id,
                            action=action, detail=detail))


def adjudicate(db: Database, researcher_id: int, frame_id: int, label: str | None) -> dict[str, Any]:
    """A researcher's decision for a frame (usually one in review); None withdraws it. Logged in frame_action
    with the decision it replaced."""

    def tx(session: Session) -> dict[str, Any]:
        state = load_state(session, frame_id)
        if state.consensus is None:  # every imported frame has one; written by refresh_consensus below
            refresh_consensus(session, state)
        row = state.consensus
        before = row.adjudicated_label
        if label is None:
            row.adjudicated_label, row.adjudicated_by, row.adjudicated_at = None, None, None
        else:
            value = check_label(state.project, label)
            if value == "unsure":
                raise Invalid("label: an adjudication must be one of the project's letters")
            row.adjudicated_label, row.adjudicated_by, row.adjudicated_at = value, researcher_id, utcnow()
        record_action(session, state, researcher_id, "adjudicate" if label is not None else "withdraw",
                      {"from": before, "to": row.adjudicated_label})
        return consensus_dict(refresh_consensus(session, state), state.project)

    return db.run_write(tx)


def recompute_consensus_in(session: Session, project: Project) -> int:
    """Every frame's consensus and vote count recomputed from its votes, inside the caller's write transaction
    (after the project's k or consensus rule changed: the same votes may now resolve, or no longer). Returns the
    number of frames."""
    ids = session.exec(
        select(Frame.id).where(Frame.project_id == project.id).order_by(Frame.id).with_for_update()
    ).all()
    for fid in ids:
        refresh_consensus(session, load_state(session, fid, project))
    return len(ids)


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
        expect = consensus_rules.resolve(labels, effective_k(project.k, frame.k_override),
                                         row.adjudicated_label if row else None, project.consensus_rule,
                                         project.min_share, bool(row and row.review_decision == "rejected"))
        if (
            row is None
            or frame.n_votes != len(labels)
            or (row.status, row.label, row.method, row.counts, row.n_votes, row.n_unsure)
            != (expect.status, expect.label, expect.method, expect.counts, expect.n_votes, expect.n_unsure)
        ):
            bad.append(frame.id)
    return bad
