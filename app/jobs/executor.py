"""Run one job attempt: claim, run the kind's runner, publish outputs, record how it ended.

How an attempt ends:
- the runner returns: its artifact folders move to artifacts/ and the job is ``succeeded`` in one transaction
  with their rows (a cancel that arrived meanwhile wins: ``cancelled``, outputs dropped);
- the runner raises after ``should_stop()`` said yes: ``cancelled`` (a person asked), requeued without counting
  the attempt (this worker is shutting down), or nothing at all (the job was taken from this worker);
- the runner raises anything else: ``failed`` with the error's message; the traceback goes to the job's log.
The attempt's work folder is always removed; the checkpoint folder only when the job is finished.
"""

from __future__ import annotations

import logging
import shutil
import threading
import traceback
from collections.abc import Callable

from app.core.config import Settings
from app.core.db import Database
from app.jobs import service
from app.jobs.context import JobContext
from app.jobs.kinds import get_kind
from app.models import JobStatus
from app.services import artifacts as artifact_service
from app.services.errors import ServiceError

log = logging.getLogger(__name__)


def error_message(exc: BaseException) -> str:
    """What a person reads: our own error classes carry a complete message, others get their type name."""
    if isinstance(exc, ServiceError):
        return exc.message
    name = type(exc).__name__
    own = name.endswith(("Error", "Exception")) and type(exc).__module__.split(".")[0] in (
        "app", "classifiers", "policy")
    text = str(exc) or name
    return text if own else f"{name}: {text}"


def _clean(ctx: JobContext, finished: bool) -> None:
    shutil.rmtree(ctx.work_dir, ignore_errors=True)
    if finished:
        shutil.rmtree(ctx.job_dir, ignore_errors=True)


def execute_job(
    db: Database,
    settings: Settings,
    job_id: int,
    worker_id: str,
    *,
    stopping: threading.Event | None = None,
    on_progress: Callable[[float, str], None] | None = None,
    running: set[int] | None = None,
) -> str | None:
    """Claim and run job ``job_id`` on this worker; returns its final status (None: not claimed, or lost).

    ``running`` (the worker's set of job ids it heartbeats) gets the id while the attempt runs.
    """
    job = service.claim_job(db, job_id, worker_id)
    if job is None:
        return None
    ctx = JobContext(db, settings, job, worker_id, stopping=stopping, on_progress=on_progress)
    # a sharded job runs its own queued shards in this thread while it waits (app/jobs/shards.py)
    ctx.run_inline = lambda child: execute_job(db, settings, child, worker_id, stopping=stopping, running=running)
    if running is not None:
        running.add(job_id)
    final: str | None = None
    try:
        try:
            # Scratch of earlier attempts (killed mid-way) is never reused: only the checkpoint folder carries over.
            if ctx.job_dir.is_dir():
                for old in ctx.job_dir.glob("attempt-*"):
                    shutil.rmtree(old, ignore_errors=True)
            ctx.work_dir.mkdir(parents=True, exist_ok=True)
            ctx.checkpoint_dir.mkdir(parents=True, exist_ok=True)
            if ctx.attempt > 1:
                ctx.log(f"attempt {ctx.attempt}: resuming from {ctx.checkpoint_dir.name}/ where the last attempt "
                        "left it")
            kind = get_kind(job.kind)
            result = kind.runner(kind.load(job.params), ctx) or {}
        except BaseException as exc:  # noqa: BLE001 - every ending is recorded, none is lost
            final = _ended_by_exception(db, settings, ctx, exc)
            if isinstance(exc, KeyboardInterrupt | SystemExit):
                raise
            return final
        final = _succeed(db, settings, ctx, result)
        return final
    finally:
        if running is not None:
            running.discard(job_id)
        _clean(ctx, finished=final in (JobStatus.succeeded.value, JobStatus.failed.value,
                                        JobStatus.cancelled.value))


def _succeed(db: Database, settings: Settings, ctx: JobContext, result: dict) -> str | None:
    try:
        staged = artifact_service.stage(settings, ctx.artifacts, ctx.job_id)
    except Exception as exc:  # noqa: BLE001 - a damaged output is the job's failure
        return _fail(db, ctx, f"the job's output is not a valid artifact: {error_message(exc)}", exc)
    try:
        ctx.flush()
        n = len(staged)
        message = f"succeeded: {n} artifact{'s' if n != 1 else ''}" if n else "succeeded"
        final = service.finish_job(
            db, ctx.job_id, ctx.worker_id, ctx.attempt, JobStatus.succeeded.value, result=result, message=message,
            lines=[*ctx.drain_lines(), service.LogLine(message + "".join(f" {row.id}" for row, _ in staged))],
            artifacts=[row for row, _ in staged],
        )
    except BaseException:
        artifact_service.unstage(staged)
        raise
    if final != JobStatus.succeeded.value:
        artifact_service.unstage(staged)
    if final is None:
        log.warning("job %s: finished on %s but the job was taken away meanwhile; outputs dropped",
                    ctx.job_id, ctx.worker_id)
    return final


def _ended_by_exception(db: Database, settings: Settings, ctx: JobContext, exc: BaseException) -> str | None:
    if ctx.stop_reason() is None and not isinstance(exc, KeyboardInterrupt | SystemExit):
        ctx.should_stop()  # a cancel that arrived since the last check explains the exception best
    reason = ctx.stop_reason()
    if reason is None and isinstance(exc, KeyboardInterrupt | SystemExit):
        reason = "shutdown"
    if reason == "lost":
        log.warning("job %s: taken from worker %s while running; this attempt's outputs are dropped",
                    ctx.job_id, ctx.worker_id)
        return None
    if reason == "cancel":
        with_lines = [*ctx.drain_lines(), service.LogLine(f"stopped: {error_message(exc)}", "warn")]
        return service.finish_job(db, ctx.job_id, ctx.worker_id, ctx.attempt, JobStatus.cancelled.value,
                                  lines=with_lines)
    if reason == "shutdown":
        try:
            ctx.flush()
        except Exception:  # noqa: BLE001 - the requeue below matters more than the last log lines
            log.exception("job %s: could not write its last log lines", ctx.job_id)
        service.release_job(db, settings, ctx.job_id, ctx.worker_id, ctx.attempt,
                            f"worker {ctx.worker_id} is shutting down")
        return JobStatus.queued.value
    return _fail(db, ctx, error_message(exc), exc)


def _fail(db: Database, ctx: JobContext, message: str, exc: BaseException) -> str | None:
    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    lines = [*ctx.drain_lines(), service.LogLine(f"failed: {message}", "error"),
             service.LogLine(f"traceback (for researchers):\n{tb}", "error")]
    return service.finish_job(db, ctx.job_id, ctx.worker_id, ctx.attempt, JobStatus.failed.value, error=message,
                              lines=lines)
