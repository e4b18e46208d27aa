"""Votes, their audit log, queue leases, skips and the consensus of each frame."""

from __future__ import annotations

import datetime as dt
from enum import StrEnum
from typing import Any

from sqlalchemy import JSON, Column, ForeignKeyConstraint, Index, UniqueConstraint
from sqlmodel import Field, SQLModel

from app.models.base import utcnow

UNSURE = "unsure"


class VoteMode(StrEnum):
    frame = "frame"  # one frame at a time
    timeline = "timeline"  # phase boundaries on an episode's timeline


class Vote(SQLModel, table=True):
    """One annotator's answer for one frame: a project letter or "unsure"."""

    __table_args__ = (
        UniqueConstraint("frame_id", "slot"),
        UniqueConstraint("frame_id", "user_id"),
        ForeignKeyConstraint(
            ["frame_id", "slot"], ["frame_slot.frame_id", "frame_slot.slot"], ondelete="CASCADE"
        ),
        Index("ix_vote_user_frame", "user_id", "frame_id"),
    )
    id: int | None = Field(default=None, primary_key=True)
    frame_id: int = Field(foreign_key="frame.id", ondelete="CASCADE")
    slot: int
    user_id: int = Field(foreign_key="user.id", ondelete="CASCADE")
    label: str = Field(max_length=16)
    mode: str = Field(default=VoteMode.frame.value, max_length=16)
    created_at: dt.datetime = Field(default_factory=utcnow)
    updated_at: dt.datetime = Field(default_factory=utcnow)


class VoteEvent(SQLModel, table=True):
    """Audit log: every cast, change and undo of a vote (who, old, new, when)."""

    __tablename__ = "vote_event"
    __table_args__ = (Index("ix_vote_event_project_at", "project_id", "at"),)
    id: int | None = Field(default=None, primary_key=True)
    project_id: int = Field(foreign_key="project.id", ondelete="CASCADE")
    frame_id: int = Field(foreign_key="frame.id", index=True, ondelete="CASCADE")
    user_id: int = Field(foreign_key="user.id", ondelete="CASCADE")
    old_label: str | None = Field(default=None, max_length=16)  # None: a new vote
    new_label: str | None = Field(default=None, max_length=16)  # None: undone
    mode: str = Field(default=VoteMode.frame.value, max_length=16)
    at: dt.datetime = Field(default_factory=utcnow)


class Lease(SQLModel, table=True):
    """A slot handed out by the queue, held for a short while so nobody else is handed it."""

    __table_args__ = (
        UniqueConstraint("frame_id", "user_id"),
        ForeignKeyConstraint(
            ["frame_id", "slot"], ["frame_slot.frame_id", "frame_slot.slot"], ondelete="CASCADE"
        ),
        Index("ix_lease_user", "user_id", "project_id"),
    )
    frame_id: int = Field(foreign_key="frame.id", primary_key=True, ondelete="CASCADE")
    slot: int = Field(primary_key=True)
    user_id: int = Field(foreign_key="user.id", ondelete="CASCADE")
    project_id: int = Field(foreign_key="project.id", ondelete="CASCADE")
    expires_at: dt.datetime


class Skip(SQLModel, table=True):
    """An annotator passed on a frame: the queue gives it to someone else."""

    user_id: int = Field(foreign_key="user.id", primary_key=True, ondelete="CASCADE")
    frame_id: int = Field(foreign_key="frame.id", primary_key=True, ondelete="CASCADE")
    at: dt.datetime = Field(default_factory=utcnow)


class ConsensusStatus(StrEnum):
    open = "open"  # fewer than k votes
    resolved = "resolved"
    review = "review"  # a tie or too many "unsure": a researcher adjudicates


class ConsensusMethod(StrEnum):
    unanimous = "unanimous"  # every vote is the label
    majority = "majority"  # more than half of the votes
    plurality = "plurality"  # the most votes, but not more than half (only the plurality rule resolves it)
    adjudicated = "adjudicated"


class Consensus(SQLModel, table=True):
    """The resolved label of a frame, recomputed from its votes inside every vote transaction."""

    __table_args__ = (Index("ix_consensus_project_status", "project_id", "status"),)
    frame_id: int = Field(foreign_key="frame.id", primary_key=True, ondelete="CASCADE")
    project_id: int = Field(foreign_key="project.id", ondelete="CASCADE")
    status: str = Field(default=ConsensusStatus.open.value, max_length=16)
    label: str | None = Field(default=None, max_length=16)
    method: str | None = Field(default=None, max_length=16)
    counts: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))  # letter -> votes
    n_votes: int = 0
    n_unsure: int = 0
    adjudicated_label: str | None = Field(default=None, max_length=16)
    adjudicated_by: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")
    adjudicated_at: dt.datetime | None = None
    # A reviewer's decision on the frame's votes ("accepted" / "rejected"; the comment is in frame_review): a
    # rejected frame is in review until a researcher adjudicates it or withdraws the rejection.
    review_decision: str | None = Field(default=None, max_length=16)
    updated_at: dt.datetime = Field(default_factory=utcnow)


class FrameAction(SQLModel, table=True):
    """What a researcher did to a frame outside the votes: reassign (clear a skip), lower its k, adjudicate,
    undo an adjudication, accept or reject its votes. One row each, with the details (reason, old and new)."""

    __tablename__ = "frame_action"
    __table_args__ = (Index("ix_frame_action_project_at", "project_id", "at"),)
    id: int | None = Field(default=None, primary_key=True)
    project_id: int = Field(foreign_key="project.id", ondelete="CASCADE")
    frame_id: int = Field(foreign_key="frame.id", index=True, ondelete="CASCADE")
    user_id: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")
    action: str = Field(max_length=32)
    detail: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))
    at: dt.datetime = Field(default_factory=utcnow)


class GoldLabel(SQLModel, table=True):
    """A researcher's known answer for a frame. The frame stays in the queue like any other (annotators are never
    told it is gold); votes on it measure each annotator's accuracy."""

    __tablename__ = "gold_label"
    frame_id: int = Field(foreign_key="frame.id", primary_key=True, ondelete="CASCADE")
    project_id: int = Field(foreign_key="project.id", index=True, ondelete="CASCADE")
    label: str = Field(max_length=16)
    created_by: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")
    created_at: dt.datetime = Field(default_factory=utcnow)


class FrameReview(SQLModel, table=True):
    """A reviewer's current decision on a frame's votes, with the comment its annotators see (the history of
    decisions is in frame_action)."""

    __tablename__ = "frame_review"
    frame_id: int = Field(foreign_key="frame.id", primary_key=True, ondelete="CASCADE")
    project_id: int = Field(foreign_key="project.id", index=True, ondelete="CASCADE")
    decision: str = Field(max_length=16)  # accepted / rejected
    comment: str = Field(default="", max_length=1000)
    reviewer_id: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")
    label: str | None = Field(default=None, max_length=16)  # the consensus label the decision was about
    at: dt.datetime = Field(default_factory=utcnow)
