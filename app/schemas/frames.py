"""Frames: the labelling page's frame (with its episode and filmstrip), a frame's detail, votes and skips."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from app.models import ConsensusMethod, ConsensusStatus
from app.schemas.common import Public, Timestamp
from app.schemas.projects import ProgressPublic
from app.schemas.suggestions import SuggestionPublic


class ConsensusPublic(Public):
    status: ConsensusStatus
    label: str | None
    method: ConsensusMethod | None
    counts: dict[str, int] = Field(description="votes per answer")
    unsure: int
    soft: dict[str, float] = Field(description="the vote shares per label (soft label)")
    adjudicated_by: str | None = Field(None, description="researchers only: who adjudicated it")


class EpisodeRef(Public):
    id: int
    name: str
    position: int
    length: int = Field(description="steps in the episode")


class Neighbour(Public):
    """A sampled frame of the same episode in the filmstrip."""

    id: int
    index: int = Field(description="its step in the episode")
    image_url: str
    my_vote: str | None
    current: bool


class FramePublic(Public):
    """A frame as the labelling page shows it: the image, its episode, the filmstrip, your vote."""

    id: int
    project: str
    image_url: str
    episode: EpisodeRef
    index: int = Field(description="its step in the episode")
    position: int = Field(description="its place among the episode's sampled frames")
    n_frames_in_episode: int
    width: int
    height: int
    my_vote: str | None
    neighbours: list[Neighbour]
    lease_expires_at: Timestamp | None = Field(description="yours to label until then (null: not leased)")
    suggestion: SuggestionPublic | None = Field(None, description="the machine label, when the project shows it "
                                                "to you now (before your vote, or after it)")
    suggestion_after_vote: bool = Field(False, description="a machine label waits to be shown after your vote "
                                        "(GET /api/frames/{id}/suggestion)")


class QueuedFrame(FramePublic):
    """The next frame to label, leased to you, with your progress counted in the same transaction."""

    progress: ProgressPublic


class VoterVote(Public):
    user: str
    simulated: bool
    label: str
    mode: str
    slot: int
    at: Timestamp


class VoteChange(Public):
    user: str
    old: str | None
    new: str | None
    mode: str
    at: Timestamp


class FrameAction(Public):
    action: str = Field(description="reassign, lower_k, adjudicate, gold, accept, reject, ...")
    user: str | None
    detail: dict[str, Any]
    at: Timestamp


class ReviewDecision(Public):
    decision: str
    comment: str
    at: Timestamp


class FrameDetail(FramePublic):
    """GET /api/frames/{id}. The fields from `votes` on are sent to researchers only."""

    k: int = Field(description="the frame's k (its own where a researcher lowered it)")
    n_votes: int
    consensus: ConsensusPublic
    votes: list[VoterVote] | None = None
    history: list[VoteChange] | None = None
    phase: str | None = Field(None, description="the oracle's label of the step (never shown to annotators)")
    pick_reason: str | None = None
    skipped_by: list[str] | None = None
    actions: list[FrameAction] | None = None
    gold: str | None = None
    review: ReviewDecision | None = None


class VotePublic(Public):
    frame_id: int
    label: str | None = Field(description="your vote (null after an undo)")
    changed: bool
    n_votes: int
    consensus: ConsensusPublic
    next: QueuedFrame | None = Field(None, description="only with ?next=1: your next frame (null when nothing "
                                     "is left)")


class SkipPublic(Public):
    ok: bool = True
    next: QueuedFrame | None = Field(None, description="only with ?next=1: your next frame (null when nothing "
                                     "is left)")
