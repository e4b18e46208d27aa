"""Background jobs: the app database is the source of truth, huey only carries "run job N" messages.

A job row holds everything a page or a worker needs: what to run (kind, params), who asked, where it stands
(status, progress, message), how often it was tried, which worker holds it and when that worker last said it is
alive. Log lines live in their own table, so the live log is one indexed range read ("lines after id X").
"""

from __future__ import annotations

import datetime as dt
from enum import StrEnum
from typing import Any

from sqlalchemy import JSON, Column, Index, Text
from sqlmodel import Field, SQLModel

from app.models.base import utcnow


class JobStatus(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


FINISHED = frozenset({JobStatus.succeeded.value, JobStatus.failed.value, JobStatus.cancelled.value})


class Job(SQLModel, table=True):
    __table_args__ = (
        Index("ix_job_status_heartbeat", "status", "heartbeat_at"),  # the reaper's scan
        Index("ix_job_created", "created_at"),
    )
    id: int | None = Field(default=None, primary_key=True)
    kind: str = Field(max_length=64, index=True)
    queue: str = Field(default="cpu", max_length=16)  # cpu or gpu: which huey queue carries it
    params: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))  # normalised
    owner_id: int | None = Field(default=None, foreign_key="user.id", index=True, ondelete="SET NULL")
    project_id: int | None = Field(default=None, foreign_key="project.id", index=True, ondelete="SET NULL")
    snapshot_id: str | None = Field(default=None, max_length=32)  # no foreign key: informative only
    status: str = Field(default=JobStatus.queued.value, max_length=16)
    cancel_requested: bool = False
    progress: float = 0.0  # 0..1
    message: str = Field(default="", max_length=500)
    error: str | None = Field(default=None, sa_column=Column(Text, nullable=True))  # the failure, for people
    result: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))
    attempts: int = 0  # claims so far (a requeue after a lost worker starts the next one)
    max_attempts: int = 3
    worker_id: str | None = Field(default=None, max_length=128)
    heartbeat_at: dt.datetime | None = None
    log_lines: int = 0  # rows in job_log (capped)
    created_at: dt.datetime = Field(default_factory=utcnow)
    enqueued_at: dt.datetime | None = None  # last time a message for it went to the queue
    started_at: dt.datetime | None = None  # start of the current (or last) attempt
    finished_at: dt.datetime | None = None
    # A shard of a sharded rollout or calibration (app/jobs/shards.py): its parent job and which shard it is
    # (unique among the parent's children). No foreign key, like snapshot_id.
    parent_id: int | None = Field(default=None, index=True)
    shard_key: str | None = Field(default=None, max_length=64)


class JobLog(SQLModel, table=True):
    __tablename__ = "job_log"
    __table_args__ = (Index("ix_job_log_job_id", "job_id", "id"),)
    id: int | None = Field(default=None, primary_key=True)
    job_id: int = Field(foreign_key="job.id", ondelete="CASCADE")
    attempt: int = 0
    at: dt.datetime = Field(default_factory=utcnow)
    level: str = Field(default="info", max_length=8)  # info, warn, error
    text: str = Field(sa_column=Column(Text, nullable=False))


class JobWorker(SQLModel, table=True):
    """A running worker process: which queues it serves, whether it has a GPU, when it last said so."""

    __tablename__ = "job_worker"
    id: str = Field(primary_key=True, max_length=128)  # host:pid:random
    host: str = Field(default="", max_length=255)
    pid: int = 0
    queues: list[str] = Field(default_factory=list, sa_column=Column(JSON, nullable=False))
    threads: int = 1
    gpus: int = 0
    started_at: dt.datetime = Field(default_factory=utcnow)
    heartbeat_at: dt.datetime = Field(default_factory=utcnow)
    stopped_at: dt.datetime | None = None
