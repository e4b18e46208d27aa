"""Projects, the datasets imported into them, and their episodes."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import JSON, Column, Text, UniqueConstraint
from sqlmodel import Field, SQLModel

from app.models.base import utcnow


class Project(SQLModel, table=True):
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(max_length=64, unique=True, index=True)  # the URL id
    title: str = Field(default="", max_length=200)
    description: str = Field(default="")
    # [{"letter": "I", "name": "Initial", "description": "...", "examples": [frame ids]}, ...] in display order
    labels: list[dict[str, Any]] = Field(default_factory=list, sa_column=Column(JSON, nullable=False))
    k: int = 3  # votes from distinct annotators each frame needs
    # How k votes resolve (app/services/consensus.py): "majority" (strict: more than half of the votes) or
    # "plurality" (the most votes, with at least `min_share` of them).
    consensus_rule: str = Field(default="majority", max_length=16)
    min_share: float = 0.0
    guidelines: str = Field(default="", sa_column=Column(Text, nullable=False))  # markdown, no HTML
    # Ids of the accounts that may label here; None: every account (app/services/stuck.py, "the project's
    # annotators"). Read with the project row, so the queue checks it without a query.
    labellers: list[int] | None = Field(default=None, sa_column=Column(JSON, nullable=True))
    created_at: dt.datetime = Field(default_factory=utcnow)
    created_by: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")


class Dataset(SQLModel, table=True):
    """One import: an episode store written under the data dir's datasets/."""

    id: int | None = Field(default=None, primary_key=True)
    project_id: int = Field(foreign_key="project.id", index=True, ondelete="CASCADE")
    name: str = Field(max_length=255)  # what the user gave (file or folder name), for display only
    store_dir: str = Field(max_length=255)  # generated folder name under datasets/
    source_format: str = Field(default="", max_length=64)
    every: int = 5
    adaptive: bool = True
    n_episodes: int = 0
    n_frames: int = 0
    created_at: dt.datetime = Field(default_factory=utcnow)
    created_by: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")


class Episode(SQLModel, table=True):
    __table_args__ = (UniqueConstraint("dataset_id", "source_index"),)
    id: int | None = Field(default=None, primary_key=True)
    project_id: int = Field(foreign_key="project.id", index=True, ondelete="CASCADE")
    dataset_id: int = Field(foreign_key="dataset.id", ondelete="CASCADE")
    source_index: int  # episode number inside the dataset's store
    position: int  # order of the episode inside the project
    name: str = Field(max_length=255)  # stable across databases: the train/val/test split hashes it
    length: int = 0  # steps
    env: str = Field(default="", max_length=64)
    seed: int | None = None
    success: bool | None = None
