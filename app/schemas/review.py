"""The review queue, stuck frames and the researchers' remedies (adjudication, reassign, a frame's own k)."""

from __future__ import annotations

from pydantic import Field

from app.schemas.common import Public
from app.schemas.frames import ConsensusPublic


class QueueVote(Public):
    user: str
    simulated: bool
    label: str


class ReviewItem(Public):
    """A frame in review (a tie, too many "unsure", rejected votes) or a stuck one (`reason` "stuck", with the
    fields of `StuckFrame`)."""

    id: int
    image_url: str
    episode: str
    episode_id: int
    index: int
    counts: dict[str, int]
    unsure: int
    reason: str
    votes: list[QueueVote]
    n_votes: int | None = None
    k: int | None = None
    needed: int | None = None
    available: int | None = None
    skipped_by: list[str] | None = None
    why: str | None = None


class ReviewQueue(Public):
    project: str
    total: int = Field(description="frames in review plus stuck frames")
    in_review: int
    stuck: int
    frames: list[ReviewItem]


class StuckFrame(Public):
    id: int
    image_url: str
    episode: str
    episode_id: int
    index: int
    n_votes: int
    k: int
    needed: int = Field(description="votes it still needs")
    available: int = Field(description="annotators who can still vote it")
    skipped_by: list[str]
    why: str


class StuckReport(Public):
    annotators: int = Field(description="the project's annotators")
    k: int
    total: int = Field(description="stuck frames (all of them; `frames` is cut to the limit)")
    frames: list[StuckFrame]


class Reassigned(Public):
    frame_id: int
    cleared_skips: list[str]


class KLowered(Public):
    frame_id: int
    k: int
    n_votes: int
    consensus: ConsensusPublic
