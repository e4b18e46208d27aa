"""Projects: the project itself (label set, k, consensus rule, counts), progress, episodes, label presets and the
agreement report."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from app.schemas.common import Public, Timestamp

VotesPerMinute = dict[str, float | None]  # by mode ("frame", "timeline"); null where a mode has no votes yet


class LabelPublic(Public):
    letter: str
    name: str
    description: str = ""
    examples: list[int] = Field(default_factory=list, description="ids of frames of the project that show it")


class ConsensusRulePublic(Public):
    rule: Literal["majority", "plurality"]
    min_share: float
    text: str = Field(description="the rule as people read it")


class ProjectCounts(Public):
    episodes: int
    frames: int
    votes: int
    votes_needed: int = Field(description="votes for every frame to have its k")
    resolved: int
    review: int
    open: int
    stuck: int | None = Field(None, description="open frames that cannot get their k votes (one project only)")


class ProjectPublic(Public):
    name: str
    title: str
    description: str
    labels: list[LabelPublic]
    k: int
    consensus: ConsensusRulePublic
    guidelines: str
    labellers: list[str] | None = Field(
        description="who may label (account names; null: every account)")
    created_at: Timestamp
    counts: ProjectCounts | None = None


class ProgressPublic(Public):
    """One annotator's progress on a project."""

    done_today: int = Field(description="votes cast today (UTC)")
    done: int
    remaining: int = Field(description="frames still open to you")
    skipped: int
    votes_per_minute: VotesPerMinute | None = None


class ProjectDetail(ProjectPublic):
    """One project as its pages read it: counts with `stuck`, everyone's rates, the caller's progress."""

    votes_per_minute: VotesPerMinute
    progress: ProgressPublic


class EpisodeSummary(Public):
    id: int
    name: str
    position: int
    length: int
    env: str | None
    success: bool | None
    frames: int
    votes: int
    votes_needed: int
    my_votes: int


class PresetLabel(Public):
    letter: str
    name: str
    description: str


class PresetPublic(Public):
    name: str
    title: str
    labels: list[PresetLabel]
    guidelines: str


# ------------------------------------------------------------------------------------------- agreement


class AgreementProgress(ProjectCounts):
    done: float | None = Field(description="share of the votes needed that are cast")


class LabelAgreement(Public):
    fleiss_kappa: float | None
    krippendorff_alpha: float | None
    votes: int


class ConfusedPair(Public):
    labels: list[str]
    count: int


class Confusion(Public):
    labels: list[str]
    matrix: list[list[int]] = Field(description="answers of ordered pairs of different annotators on a frame")
    top_pairs: list[ConfusedPair]


class AnnotatorAgreement(Public):
    user: str
    simulated: bool
    votes: int
    unsure: int
    agreement_with_consensus: float | None
    agreement_with_oracle: float | None
    votes_per_hour: float | None
    gold_votes: int
    gold_accuracy: float | None
    accepted: int
    rejected: int


class ModeRate(Public):
    votes: int
    active_minutes: float | None
    votes_per_minute: float | None


class GrammarBreak(Public):
    index: int
    frame_id: int
    label: str
    after: str
    after_index: int


class FlaggedEpisode(Public):
    episode_id: int
    episode: str
    sequence: str = Field(description="the consensus labels' runs, in step order")
    breaks: list[GrammarBreak]


class PhaseGrammar(Public):
    checked: bool
    episodes_checked: int
    episodes_flagged: int
    flagged: list[FlaggedEpisode]


class SuggesterAnnotator(Public):
    user: str
    votes: int = Field(description="label votes on frames with a suggestion")
    agreement: float


class SuggesterAgreement(Public):
    """Annotators against the machine suggestions, and the suggester against the consensus and the oracle."""

    source: str
    artifact_id: str | None
    display: str = Field(description='"before": annotators saw it first, so their agreement with it is anchored')
    frames_with_suggestion: int
    vs_consensus: float | None
    vs_consensus_frames: int
    vs_oracle: float | None
    annotators: list[SuggesterAnnotator]


class AgreementPublic(Public):
    project: str
    k: int
    labels: list[str]
    progress: AgreementProgress
    frames_voted: int
    fleiss_kappa: float | None
    fleiss_frames: int
    krippendorff_alpha: float | None
    per_label: dict[str, LabelAgreement]
    confusion: Confusion
    annotators: list[AnnotatorAgreement]
    votes_per_minute_by_mode: dict[str, ModeRate]
    review: int
    consensus_vs_oracle: float | None
    phase_grammar: PhaseGrammar
    suggester: SuggesterAgreement | None = None
