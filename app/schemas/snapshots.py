"""Label snapshots: a frozen, hashed copy of a project's consensus labels."""

from __future__ import annotations

from pydantic import Field

from app.schemas.common import Public, Timestamp


class SnapshotPublic(Public):
    id: str
    project: str
    content_hash: str
    classes: list[str]
    n_frames: int
    counts: dict[str, int] = Field(description="frames per label")
    splits: dict[str, int] = Field(description="frames per split (train, val, test)")
    created_at: Timestamp
    env: str = Field(description='the task of its episodes ("" for several or none recorded)')
