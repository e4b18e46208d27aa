"""What a running job sees: its params, folders, progress/log reporting, the stop check, artifact hand-in.

Reporting is throttled so a trainer may call ``progress()`` every batch: the context keeps the newest progress
and the pending log lines and writes them in one transaction at most every FLUSH_S seconds (and at the end).
``should_stop()`` is as cheap: it reads the job's cancel flag at most once a second (DASIP_JOB_HEARTBEAT_S caps
it) and answers from memory in between.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.core.config import Settings
from app.core.db import Database
from app.jobs import service
from app.jobs.config import job_config
from app.models import Job, JobStatus
from app.services.artifacts import PendingArtifact

FLUSH_S = 0.5


class JobCancelled(Exception):
    """Raised by ``JobContext.check_stop()``: the job was cancelled, its worker is stopping or lost the job."""


class JobContext:
    """Handed to a kind's runner: ``runner(params, ctx)``."""

    def __init__(self, db: Database, settings: Settings, job: Job, worker_id: str, *,
                 stopping: threading.Event | None = None,
                 on_progress: Callable[[float, str], None] | None = None) -> None:
        self.db = db
        self.settings = settings
        self.job_id = int(job.id)  # type: ignore[arg-type]
        self.kind = job.kind
        self.params: dict[str, Any] = dict(job.params)
        self.queue = job.queue
        self.attempt = job.attempts
        self.max_attempts = job.max_attempts
        self.owner_id = job.owner_id
        self.project_id = job.project_id
        self.snapshot_id = job.snapshot_id
        self.parent_id = job.parent_id
        self.shard_key = job.shard_key
        self.worker_id = worker_id
        self.job_dir = settings.jobs_dir / str(self.job_id)
        # Survives requeues: a trainer's resume state lives here.
        self.checkpoint_dir = self.job_dir / "checkpoint"
        # Scratch of this attempt (outputs are written here, then moved into artifacts/ when the job succeeds).
        self.work_dir = self.job_dir / f"attempt-{self.attempt}"
        self.artifacts: list[PendingArtifact] = []
        self._stopping = stopping or threading.Event()
        self._on_progress = on_progress
        self._check_s = job_config(settings).cancel_check_s
        self._lock = threading.Lock()
        self._lines: list[service.LogLine] = []
        self._progress: float | None = None
        self._message: str | None = None
        self._last_message = ""
        self._last_flush = 0.0
        self._last_check = time.monotonic()
        self.cancel_requested = False
        self.lost = False
        # Runs another queued job (a shard of this one) in this thread, as the worker would (set by the executor).
        self.run_inline: Callable[[int], str | None] | None = None

    # ----------------------------------------------------------------------------------------- reporting

    def progress(self, fraction: float, message: str = "") -> None:
        """Where the job stands (0..1) and what it does; a new message is also a log line."""
        with self._lock:
            self._progress = float(fraction)
            if message:
                self._message = message
                if message != self._last_message:
                    self._lines.append(service.LogLine(message))
                    self._last_message = message
        if self._on_progress is not None:
            self._on_progress(float(fraction), message)
        self._maybe_flush()

    def log(self, text: str, level: str = "info") -> None:
        with self._lock:
            self._lines.append(service.LogLine(str(text), level))
        self._maybe_flush()

    def _maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= FLUSH_S:
            self.flush()

    def flush(self) -> None:
        with self._lock:
            lines, self._lines = self._lines, []
            progress, message = self._progress, self._message
            self._progress = self._message = None
        if not lines and progress is None and message is None:
            return
        mine, cancel = service.report(self.db, self.job_id, self.worker_id, self.attempt, progress=progress,
                                      message=message, lines=lines)
        now = time.monotonic()
        self._last_flush = self._last_check = now
        self.lost = self.lost or not mine
        self.cancel_requested = self.cancel_requested or (mine and cancel)

    def drain_lines(self) -> list[service.LogLine]:
        """The lines not written yet (the final transaction writes them)."""
        with self._lock:
            lines, self._lines = self._lines, []
        return lines

    # ----------------------------------------------------------------------------------------- stopping

    @property
    def stopping(self) -> bool:
        return self._stopping.is_set()

    def stop_reason(self) -> str | None:
        if self.lost:
            return "lost"
        if self.cancel_requested:
            return "cancel"
        if self._stopping.is_set():
            return "shutdown"
        return None

    def should_stop(self) -> bool:
        """True once the job is cancelled, the worker is shutting down or the job was taken away (reaped)."""
        if self.stop_reason() is not None:
            return True
        now = time.monotonic()
        if self._lines and now - self._last_flush >= FLUSH_S:
            self.flush()
        elif now - self._last_check >= self._check_s:
            self._last_check = now
            state = service.job_state(self.db, self.job_id)
            if state is None:
                self.lost = True
            else:
                status, worker, attempts, cancel = state
                if status != JobStatus.running.value or worker != self.worker_id or attempts != self.attempt:
                    self.lost = True
                self.cancel_requested = self.cancel_requested or cancel
        return self.stop_reason() is not None

    def pause(self, seconds: float) -> None:
        """Sleep up to `seconds`, less when the worker starts shutting down."""
        self._stopping.wait(seconds)

    def check_stop(self) -> None:
        if self.should_stop():
            raise JobCancelled({"lost": "the job was taken from this worker", "cancel": "cancelled",
                                "shutdown": "the worker is shutting down"}[self.stop_reason() or "cancel"])

    # ----------------------------------------------------------------------------------------- outputs

    def add_artifact(self, folder: str | Path, *, name: str = "", project_id: int | None = None) -> None:
        """Register a finished artifact folder (inside ``work_dir``); it is published when the job succeeds."""
        folder = Path(folder)
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder}: no artifact folder to register")
        self.artifacts.append(PendingArtifact(folder, name, project_id if project_id is not None else self.project_id))
