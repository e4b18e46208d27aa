"""Background jobs: a job (with its log when followed), the workers, the kinds the new-job form offers."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from app.models import JobStatus
from app.schemas.common import Public, Timestamp


class JobLogLine(Public):
    id: int
    at: Timestamp | None
    level: str = Field(description="info, warn or error")
    attempt: int
    text: str


class ShardPublic(Public):
    """One shard of a sharded rollout or calibration, as its parent lists it."""

    id: int
    shard_key: str | None
    status: JobStatus
    progress: float
    message: str
    attempts: int
    worker_id: str | None
    error: str | None


class JobPublic(Public):
    id: int
    kind: str
    queue: str = Field(description="cpu or gpu")
    status: JobStatus
    params: dict[str, Any] = Field(description="the kind's parameters, normalised")
    owner: str | None
    owner_id: int | None
    project: str | None
    snapshot_id: str | None
    progress: float = Field(description="0..1")
    message: str
    error: str | None
    result: dict[str, Any] = Field(description="what the job produced (its kind says what)")
    cancel_requested: bool
    attempts: int
    max_attempts: int
    worker_id: str | None
    heartbeat_at: Timestamp | None
    created_at: Timestamp | None
    started_at: Timestamp | None
    finished_at: Timestamp | None
    log_lines: int
    artifacts: list[str] = Field(description="ids of the artifacts it published")
    finished: bool
    parent_id: int | None = Field(None, description="the sharded job this one is a shard of")
    shard_key: str | None = Field(None, description="the shard's name within its parent (e.g. base-1)")
    shards: list[ShardPublic] | None = Field(None, description="a sharded job's shards (empty for a plain job)")


class JobDetail(JobPublic):
    """A job followed with its log: the lines after `log_after`; poll again with `log_next`."""


    log: list[JobLogLine] | None = None
    log_next: int | None = None


class WorkerPublic(Public):
    id: str
    host: str
    pid: int
    queues: list[str]
    threads: int
    gpus: int
    started_at: Timestamp | None
    heartbeat_at: Timestamp | None
    alive: bool = Field(description="its heartbeat is fresh")
    running: int = Field(description="jobs it runs now")


class JobKindPublic(Public):
    kind: str
    title: str
    description: str
    queue: str
    schema_: dict[str, Any] = Field(alias="schema", serialization_alias="schema",
                                    description="JSON schema of the parameters a web request may set")
    produces_artifacts: bool
    form: bool = Field(description="offered on the new-job form")
