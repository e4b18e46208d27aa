"""Episodes: the timeline view of one episode, a timeline save's outcome, the motion context around a step."""

from __future__ import annotations

from pydantic import Field

from app.schemas.common import Public


class EpisodeFrame(Public):
    id: int
    index: int = Field(description="its step in the episode")
    image_url: str
    n_votes: int
    k: int = Field(description="the frame's own k")
    full: bool = Field(description="it has its k votes")
    my_vote: str | None


class EpisodePublic(Public):
    id: int
    project: str
    name: str
    position: int
    length: int = Field(description="steps in the episode")
    k: int = Field(description="the project's k")
    previous_id: int | None
    next_id: int | None
    frames: list[EpisodeFrame] = Field(description="the sampled frames in step order, each with your vote")


class TimelineResult(Public):
    voted: int = Field(description="frames that got a new vote")
    changed: int = Field(description="frames whose vote changed")
    unchanged: int
    full: list[int] = Field(description="ids of frames that already had their k votes (not voted)")


class ClipStep(Public):
    index: int
    image_url: str
    offset_s: float = Field(description="seconds from the centre step")


class ClipPublic(Public):
    episode_id: int
    fps: float = Field(description="the episode's recorded rate")
    center: int
    start: int
    stop: int
    steps: list[ClipStep]
