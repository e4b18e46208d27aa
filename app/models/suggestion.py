"""Machine suggestions: a suggester's label for each frame, with its confidence, kept apart from the votes.

A suggestion is never a vote: it has no slot, no vote event and never enters a consensus or a snapshot. Rows are
keyed by (frame, source): `source` names what made them ("artifact": a classifier artifact's predictions;
"difficulty": the policy's own difficulty labels, imported from a `dasip difficulty label` file). The project's
`Suggester` row says which source annotators see, when they see it (before their vote or only after it), which
queue order the project uses, and the active-learning state (retrain every N new consensus labels).
"""

from __future__ import annotations

import datetime as dt
from enum import StrEnum
from typing import Any

from sqlalchemy import JSON, Column, Index
from sqlmodel import Field, SQLModel

from app.models.base import utcnow


class SuggestionSource(StrEnum):
    artifact = "artifact"  # a classifier artifact's predictions
    difficulty = "difficulty"  # the policy's difficulty labels (app.services.difficulty_suggestions)


class SuggestionDisplay(StrEnum):
    before = "before"  # annotators see it before they vote (anchors them)
    after = "after"  # only on frames they have voted
    hidden = "hidden"  # never on the labelling page; researchers still read it through the API


class QueueOrder(StrEnum):
    breadth_first = "breadth-first"  # fewest votes first, then episode order
    uncertainty = "uncertainty"  # the suggester's lowest top probability first
    margin = "margin"  # the smallest gap between the top two probabilities first
    disagreement = "disagreement"  # the frame the retrain job's committee of CNNs disagrees on most first


class Suggestion(SQLModel, table=True):
    __table_args__ = (
        # The active-learning queue walks this index from the most uncertain frame down.
        Index("ix_suggestion_order", "project_id", "source", "uncertainty"),
        # ... and the disagreement order this one, from the most disputed frame down
        Index("ix_suggestion_disagreement", "project_id", "source", "disagreement"),
    )
    frame_id: int = Field(foreign_key="frame.id", primary_key=True, ondelete="CASCADE")
    source: str = Field(primary_key=True, max_length=16)
    project_id: int = Field(foreign_key="project.id", ondelete="CASCADE")
    label: str = Field(max_length=16)
    confidence: float = 0.0  # the top probability
    margin: float = 0.0  # top minus second probability
    uncertainty: float = 0.0  # what the project's queue order sorts on (1 - confidence or 1 - margin), high first
    probs: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))  # letter -> p
    # the suggester's committee: mean KL of its members to their mean (classifiers.uncertainty.disagreement);
    # None when the artifact was trained without a committee
    disagreement: float | None = None
    artifact_id: str | None = Field(default=None, max_length=32)  # no foreign key: the artifact may be removed
    created_at: dt.datetime = Field(default_factory=utcnow)


class Suggester(SQLModel, table=True):
    """A project's suggester and active-learning settings (one row per project, made when first set)."""

    project_id: int = Field(foreign_key="project.id", primary_key=True, ondelete="CASCADE")
    source: str = Field(default=SuggestionSource.artifact.value, max_length=16)
    artifact_id: str | None = Field(default=None, foreign_key="artifact.id", ondelete="SET NULL", max_length=32)
    display: str = Field(default=SuggestionDisplay.after.value, max_length=16)
    queue_order: str = Field(default=QueueOrder.breadth_first.value, max_length=16)
    # Active learning: retrain the CNN after this many new consensus labels (None: never by itself).
    retrain_every: int | None = None
    retrain_epochs: int = 30
    # CNNs each retrain trains (1: the suggester alone); 2 or more: a committee whose disagreement the
    # disagreement order sorts on
    committee: int = 1
    retrain_base: int = 0  # consensus labels when the last retrain was submitted
    retrain_job_id: int | None = Field(default=None, foreign_key="job.id", ondelete="SET NULL")
    suggest_job_id: int | None = Field(default=None, foreign_key="job.id", ondelete="SET NULL")
    message: str = Field(default="", max_length=500)  # what active learning last did or why it could not
    computed_at: dt.datetime | None = None  # when the suggestions of `artifact_id` (or the difficulty file) were written
    # Source "difficulty": what the imported labels file was (name, env, checkpoint, triples, rule, counts).
    difficulty: dict[str, Any] | None = Field(default=None, sa_column=Column(JSON, nullable=True))
    updated_by: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")
    updated_at: dt.datetime = Field(default_factory=utcnow)
