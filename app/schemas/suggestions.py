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


class DifficultyFile(Public):
    """The policy's difficulty labels a project imported as its suggester (source "difficulty")."""

    file: str | None = Field(description="the labels file's name")
    env: str | None
    store: str | None = Field(description="the episode store the labels were measured on")
    checkpoint: str | None
    cheap: str | None = Field(description="the cheap triple")
    costly: str | None = Field(description="the costly triple")
    horizon: int | None
    threshold: float | None = Field(description="gain above which a frame is H")
    share: float | None = Field(description="or: the top share of frames by gain that is H")
    map: dict[str, str] = Field(description="file key (L, H, or a phase_budget such as C+) -> project letter")
    rows: int
    episodes: int = Field(description="episodes of the file the project holds")
    matched: int = Field(description="rows whose (episode, step) is a frame of the project")
    unmatched: int
    unmapped: int = Field(description="matched rows the map names no letter for")
    written: int
    imported_at: str


class SuggesterPublic(Public):
    """A project's suggester (an artifact, or the policy's difficulty labels), when annotators see its answers,
    the queue order, retraining."""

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
    difficulty: DifficultyFile | None = Field(None, description='source "difficulty": the imported file')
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


class DifficultyImportPublic(Public):
    """What importing a difficulty labels file did: rows matched to frames, and the suggester now."""

    project: str
    file: str | None
    env: str | None
    rows: int
    episodes: int
    matched: int
    unmatched: int
    unmapped: int
    written: int
    frames: int = Field(description="frames of the project (those without a matched row have no suggestion)")
    by_label: dict[str, int]
    mean_confidence: float
    suggester: SuggesterPublic
