"""Label snapshots: a frozen, hashed copy of a project's consensus labels for training."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import JSON, Column, UniqueConstraint
from sqlmodel import Field, SQLModel

from app.models.base import utcnow


class Snapshot(SQLModel, table=True):
    __table_args__ = (UniqueConstraint("project_id", "content_hash"),)
    id: str = Field(primary_key=True, max_length=32)
    project_id: int = Field(foreign_key="project.id", index=True, ondelete="CASCADE")
    content_hash: str = Field(max_length=64)  # sha256 over the sorted rows
    classes: list[str] = Field(default_factory=list, sa_column=Column(JSON, nullable=False))
    n_frames: int = 0
    counts: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))  # label -> frames
    splits: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))  # split -> frames
    created_at: dt.datetime = Field(default_factory=utcnow)
    created_by: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")


class SnapshotRow(SQLModel, table=True):
    """One frozen frame; keeps what training needs even if the frame's votes change later."""

    __tablename__ = "snapshot_row"
    snapshot_id: str = Field(foreign_key="snapshot.id", primary_key=True, max_length=32, ondelete="CASCADE")
    frame_id: int = Field(primary_key=True)  # no foreign key: the snapshot outlives edits
    episode: str = Field(max_length=255)
    index: int
    image_hash: str = Field(max_length=64)
    image_ext: str = Field(max_length=8)
    label: str = Field(max_length=16)
    method: str = Field(max_length=16)
    soft: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))  # letter -> p
    n_votes: int = 0
    agreement: float = 0.0  # share of the frame's votes that equal the consensus
    split: str = Field(max_length=8)
    phase: str | None = Field(default=None, max_length=8)
