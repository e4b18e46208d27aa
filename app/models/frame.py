"""Frames (images chosen for labelling) and their numbered vote slots."""

from __future__ import annotations

from sqlalchemy import CheckConstraint, Index, UniqueConstraint, text
from sqlmodel import Field, SQLModel


class Frame(SQLModel, table=True):
    __table_args__ = (
        UniqueConstraint("episode_id", "index"),
        # The queue's breadth-first order: fewest votes first, then episode order.
        Index("ix_frame_queue", "project_id", "n_votes", "seq"),
        CheckConstraint("n_votes >= 0", name="n_votes_nonnegative"),
        # The few frames with a lowered k, for the progress count: partial and covering, so the count reads
        # only them (a plain index on k_override lost to ix_frame_queue in SQLite's planner).
        Index("ix_frame_lowered", "project_id", "n_votes", "k_override", sqlite_where=text("k_override IS NOT NULL"),
              postgresql_where=text("k_override IS NOT NULL")),
    )
    id: int | None = Field(default=None, primary_key=True)
    project_id: int = Field(foreign_key="project.id", ondelete="CASCADE")
    episode_id: int = Field(foreign_key="episode.id", index=True, ondelete="CASCADE")
    index: int  # step index inside the episode
    seq: int  # position in the project's episode order (episode position, then index)
    image_hash: str = Field(max_length=64)  # sha256 of the stored image file: frames/<h[:2]>/<h>.<ext>
    image_ext: str = Field(max_length=8)  # "jpg" or "png"
    width: int = 0
    height: int = 0
    # The oracle's letter, when the source has one. Never shown to annotators.
    phase: str | None = Field(default=None, max_length=8)
    pick_reason: str = Field(default="", max_length=64)  # why extract_frames chose it
    n_votes: int = 0  # kept equal to the number of vote rows inside each vote transaction
    # A researcher lowered this frame's k below the project's (it could not get its votes); None: the project's.
    # The reason is in frame_action. The frame's slot rows are kept equal to 0..k-1 of its own k.
    k_override: int | None = None


class FrameSlot(SQLModel, table=True):
    """Slots 0..k-1 of a frame. A vote must take one (foreign key), so no frame can get more than k votes."""

    __tablename__ = "frame_slot"
    frame_id: int = Field(foreign_key="frame.id", primary_key=True, ondelete="CASCADE")
    slot: int = Field(primary_key=True)
