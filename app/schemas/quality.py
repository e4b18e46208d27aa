"""Quality control: gold frames, reviewers' decisions, the spot-check sample, an annotator's own quality."""

from __future__ import annotations

from pydantic import Field

from app.schemas.common import Public, Timestamp
from app.schemas.frames import ConsensusPublic


class GoldSet(Public):
    frame_id: int
    gold: str | None = Field(description="the frame's known answer (null: no longer a gold frame)")


class GoldFrame(Public):
    frame_id: int
    image_url: str
    episode: str
    index: int
    label: str
    votes: int
    correct: int


class GoldAnnotator(Public):
    user: str
    votes: int
    correct: int
    accuracy: float


class GoldReport(Public):
    frames: list[GoldFrame]
    annotators: list[GoldAnnotator]


class ReviewOutcome(Public):
    frame_id: int
    decision: str | None = Field(description="accepted, rejected, or null once withdrawn")
    comment: str | None
    consensus: ConsensusPublic


class SpotCheckFrame(Public):
    id: int
    image_url: str
    index: int
    episode: str
    label: str | None
    method: str | None


class Adjudication(Public):
    frame_id: int
    image_url: str
    label: str
    at: Timestamp | None
    by: str | None
    index: int
    episode: str


class GoldScore(Public):
    votes: int
    correct: int
    accuracy: float | None


class ReviewCounts(Public):
    accepted: int
    rejected: int


class Feedback(Public):
    frame_id: int
    image_url: str
    decision: str
    comment: str
    reviewer: str | None
    at: Timestamp
    my_label: str
    consensus: str | None


class MyQuality(Public):
    resolved_voted: int
    agreement_with_consensus: float | None
    gold: GoldScore
    reviews: ReviewCounts
    feedback: list[Feedback] = Field(description="reviewers' decisions on frames you voted, newest first")
