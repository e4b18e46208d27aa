"""Machine suggestions and a project's suggester (app/api/routes/suggestions.py)."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from app.schemas.common import Public


class SuggesterArtifact(Public):
    id: str
    name: str
    kind: str
    classes: list[str]
    accuracy: float | None
    committee: int = Field(1, description="networks it was trained with (1: no committee, no disagreement)")


class SuggesterJob(Public):
    id: int
    kind: str
    status: str
    progress: float | None
    message: str | None
    error: str | None


class SuggesterPublic(Public):
    """A project's suggester: the artifact, when annotators see its answers, the queue order, retraining."""

    project: str
    source: str
    artifact: SuggesterArtifact | None
    display: str
    queue_order: str
    suggestions: int = Field(description="frames with a suggestion from this source")
    with_disagreement: int = Field(0, description="of those, frames with a committee disagreement (what the "
                                   "disagreement order serves first)")
    committee: int = Field(1, description="CNNs each retrain trains (1: the suggester alone)")
    frames: int
    computed_at: str | None
    retrain_every: int | None
    retrain_epochs: int | None
    consensus_labels: int
    new_since_retrain: int
    retrain_job: SuggesterJob | None
    suggest_job: SuggesterJob | None
    message: str | None
    job_id: int | None = Field(None, description="the job just started (refresh, retrain)")


class SuggestionPublic(Public):
    """A machine label: never a vote, never counted in consensus."""

    label: str
    confidence: float
    margin: float | None
    source: str
    artifact_id: str | None
    machine: bool = True
    display: str | None = Field(None, description="on the labelling page: before or after the vote")


class SuggestionRow(SuggestionPublic):
    frame_id: int
    uncertainty: float | None
    disagreement: float | None = Field(None, description="the committee's: mean KL of its members to their mean")
    probs: Any
    consensus: str | None


class SuggestionsPublic(Public):
    project: str
    source: str
    suggestions: list[SuggestionRow]


class FrameSuggestion(Public):
    """One frame's suggestion as the labelling page may show it to the caller."""

    frame_id: int
    my_vote: str | None
    suggestion: SuggestionPublic | None
    suggestion_after_vote: bool
