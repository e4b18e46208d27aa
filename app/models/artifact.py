"""The artifact registry: one row per classifier artifact folder under the data dir's artifacts/.

The folder (manifest.json and weights) is the artifact; the row is what the registry lists and compares
without opening folders: kind, the snapshot it learned from, a summary of its metrics, the job that made it.
Rows are inserted in the same transaction that marks their job succeeded, so a row always has its folder.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import JSON, Column, Index
from sqlmodel import Field, SQLModel

from app.models.base import utcnow


class Artifact(SQLModel, table=True):
    __table_args__ = (Index("ix_artifact_snapshot", "snapshot_id", "created_at"),)
    id: str = Field(primary_key=True, max_length=32)  # art-<16 hex>
    kind: str = Field(max_length=32, index=True)  # cnn, resnet18, fewshot-vlm, lora-vlm
    name: str = Field(default="", max_length=200)  # for people: "cnn on snap-... (job 12)"
    path: str = Field(max_length=255)  # relative to the data dir: artifacts/<id>
    project_id: int | None = Field(default=None, foreign_key="project.id", index=True, ondelete="SET NULL")
    snapshot_id: str | None = Field(default=None, max_length=32)
    snapshot_hash: str | None = Field(default=None, max_length=64)
    env: str = Field(default="", max_length=64)  # the task its frames came from ("" unknown): the manifest's env
    classes: list[str] = Field(default_factory=list, sa_column=Column(JSON, nullable=False))
    metrics: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))  # summary
    mapping_version: int = 1
    size_bytes: int = 0
    job_id: int | None = Field(default=None, foreign_key="job.id", index=True, ondelete="SET NULL")
    created_by: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")
    created_at: dt.datetime = Field(default_factory=utcnow)
