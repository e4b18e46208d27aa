"""Jobs in the app database: claim, report, finish, cancel, list, reap. Each change is one transaction.

Submitting (which needs the job kinds) is app.jobs.submit.

The job row is the source of truth; a huey message only wakes a worker up. So:
- **claim**: a worker that receives "run job N" takes the row in one write transaction (row lock on PostgreSQL,
  BEGIN IMMEDIATE on SQLite) and only when it is still ``queued``; a duplicate or stale message finds it running
  or finished and does nothing. Two workers never run one attempt.
- **report**: progress, messages and log lines from the running attempt are written only while the row still
  names that worker and attempt; a worker that lost its job (reaped) learns it from the next report.
- **reap**: a running job whose heartbeat is older than DASIP_JOB_STALE_S lost its worker (``kill -9``, a crash,
  a lost machine). It goes back to the queue (the next attempt resumes from the job's checkpoint folder) until
  ``max_attempts`` is used up, then fails with a message saying so. Queued jobs whose message went missing are
  put on the queue again.
"""

from __future__ import annotations

import datetime as dt
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import delete, func, update
from sqlmodel import Session, col, select

from app.core.config import Settings
from app.core.db import Database
from app.jobs import queues
from app.jobs.config import job_config
from app.models import Artifact, Job, JobLog, JobStatus, JobWorker, Project, Role, User, utcnow
from app.models.job import FINISHED
from app.services.errors import Conflict, Forbidden, Invalid, NotFound

log = logging.getLogger(__name__)

MAX_LOG_LINES = 5000  # per job; errors may add a few more
MAX_LINE_CHARS = 20_000  # a traceback fits


@dataclass(frozen=True)
class LogLine:
    text: str
    level: str = "info"
    at: dt.datetime | None = None


def lock_job(session: Session, job_id: int) -> Job | None:
    # FOR UPDATE on PostgreSQL; SQLite has no row locks, its write transactions start with BEGIN IMMEDIATE.
    return session.exec(select(Job).where(Job.id == job_id).with_for_update()).first()


def add_lines(session: Session, job: Job, lines: Iterable[LogLine], attempt: int | None = None) -> None:
    for line in lines:
        if job.log_lines >= MAX_LOG_LINES and line.level != "error":
            if job.log_lines == MAX_LOG_LINES:
                session.add(JobLog(job_id=job.id, attempt=job.attempts, level="warn",
                                   text=f"log capped at {MAX_LOG_LINES} lines: later lines (except errors) dropped"))
                job.log_lines += 1
            continue
        if job.log_lines >= MAX_LOG_LINES + 100:
            continue
        text = line.text if len(line.text) <= MAX_LINE_CHARS else line.text[:MAX_LINE_CHARS] + " [cut]"
        session.add(JobLog(job_id=job.id, attempt=job.attempts if attempt is None else attempt, level=line.level,
                           text=text, at=line.at or utcnow()))
        job.log_lines += 1


def fail_unclaimed(db: Database, job_id: int, message: str) -> None:
    """A queued job that never reached its queue: failed with the reason (a claimed one is left alone)."""

    def tx(session: Session) -> None:
        job = lock_job(session, job_id)
        if job is not None and job.status == JobStatus.queued.value:
            job.status, job.error, job.message, job.finished_at = JobStatus.failed.value, message, message, utcnow()
            add_lines(session, job, [LogLine(message, "error")])

    db.run_write(tx)


# ------------------------------------------------------------------------------------------------ worker side


def claim_job(db: Database, job_id: int, worker_id: str) -> Job | None:
    """Take a queued job for this worker (one transaction); None when it is not queued (any more)."""

    def tx(session: Session) -> Job | None:
        job = lock_job(session, job_id)
        if job is None or job.status != JobStatus.queued.value:
            return None
        now = utcnow()
        if job.cancel_requested:
            job.status, job.finished_at, job.message = JobStatus.cancelled.value, now, "cancelled before it started"
            return None
        job.status = JobStatus.running.value
        job.worker_id = worker_id
        job.attempts += 1
        job.heartbeat_at = now
        job.started_at = now
        job.message = f"started on {worker_id}"
        add_lines(session, job, [LogLine(f"attempt {job.attempts} of {job.max_attempts} started on worker {worker_id}")])
        session.flush()
        return Job.model_validate(job.model_dump())

    return db.run_write(tx)


def job_state(db: Database, job_id: int) -> tuple[str, str | None, int, bool] | None:
    """(status, worker_id, attempts, cancel_requested): the cheap read behind should_stop()."""
    with db.read() as session:
        row = session.exec(
            select(Job.status, Job.worker_id, Job.attempts, Job.cancel_requested).where(Job.id == job_id)
        ).first()
    return None if row is None else (row[0], row[1], int(row[2]), bool(row[3]))


def report(db: Database, job_id: int, worker_id: str, attempt: int, *, progress: float | None = None,
           message: str | None = None, lines: Sequence[LogLine] = ()) -> tuple[bool, bool]:
    """Write progress and log lines of a running attempt. Returns (still this worker's, cancel requested)."""

    def tx(session: Session) -> tuple[bool, bool]:
        job = lock_job(session, job_id)
        if job is None or job.status != JobStatus.running.value or job.worker_id != worker_id \
                or job.attempts != attempt:
            return False, True
        if progress is not None:
            job.progress = round(min(1.0, max(0.0, float(progress))), 6)
        if message is not None:
            job.message = message[:500]
        job.heartbeat_at = utcnow()
        add_lines(session, job, lines)
        return True, bool(job.cancel_requested)

    return db.run_write(tx)


def heartbeat(db: Database, worker_id: str, job_ids: Sequence[int]) -> None:
    """The worker is alive, and so are its running jobs (one transaction)."""

    def tx(session: Session) -> None:
        now = utcnow()
        if job_ids:
            session.exec(
                update(Job)
                .where(col(Job.id).in_(list(job_ids)), Job.worker_id == worker_id,
                       Job.status == JobStatus.running.value)
                .values(heartbeat_at=now)
            )
        session.exec(update(JobWorker).where(JobWorker.id == worker_id).values(heartbeat_at=now))

    db.run_write(tx)


def register_worker(db: Database, worker: JobWorker) -> None:
    def tx(session: Session) -> None:
        session.merge(worker)

    db.run_write(tx)


def worker_stopped(db: Database, worker_id: str) -> None:
    def tx(session: Session) -> None:
        session.exec(update(JobWorker).where(JobWorker.id == worker_id).values(stopped_at=utcnow()))

    db.run_write(tx)


def finish_job(db: Database, job_id: int, worker_id: str, attempt: int, status: str, *,
               error: str | None = None, result: dict[str, Any] | None = None, message: str = "",
               lines: Sequence[LogLine] = (), artifacts: Sequence[Artifact] = ()) -> str | None:
    """End the attempt with ``status``; artifact rows are inserted in the same transaction as succeeded.

    Returns the status written, or None when the job is no longer this attempt's (nothing is written then).
    A cancel that was asked for while the job finished wins over success: its outputs are dropped.
    """

    def tx(session: Session) -> str | None:
        job = lock_job(session, job_id)
        if job is None or job.status != JobStatus.running.value or job.worker_id != worker_id \
                or job.attempts != attempt:
            return None
        final = status
        if status == JobStatus.succeeded.value and job.cancel_requested:
            final = JobStatus.cancelled.value
        add_lines(session, job, lines)
        now = utcnow()
        job.status, job.finished_at, job.heartbeat_at = final, now, now
        if final == JobStatus.succeeded.value:
            job.progress = 1.0
            job.result = dict(result or {})
            job.message = message or "succeeded"
            for art in artifacts:
                art.job_id = job.id
                art.created_by = job.owner_id
                session.add(art)
        elif final == JobStatus.cancelled.value:
            job.message = "cancelled"
            add_lines(session, job, [LogLine("cancelled: no outputs were kept", "warn")])
        else:
            job.error = error or "failed"
            job.message = (error or "failed").splitlines()[0][:500]
        return final

    return db.run_write(tx)


def release_job(db: Database, settings: Settings, job_id: int, worker_id: str, attempt: int, reason: str) -> bool:
    """Hand a running job back to the queue (the worker is shutting down); the attempt is not counted."""

    def tx(session: Session) -> bool:
        job = lock_job(session, job_id)
        if job is None or job.status != JobStatus.running.value or job.worker_id != worker_id \
                or job.attempts != attempt:
            return False
        if job.cancel_requested:
            job.status, job.finished_at, job.message = JobStatus.cancelled.value, utcnow(), "cancelled"
            add_lines(session, job, [LogLine(f"{reason}; the job was being cancelled: cancelled", "warn")])
            return False
        job.status, job.worker_id, job.attempts = JobStatus.queued.value, None, job.attempts - 1
        job.message = "requeued"
        job.enqueued_at = utcnow()
        add_lines(session, job, [LogLine(f"{reason}: back on the queue, the next attempt resumes from the checkpoint",
                                          "warn")])
        return True

    requeue = db.run_write(tx)
    if requeue:
        _dispatch(db, settings, job_id)
    return requeue


def _dispatch(db: Database, settings: Settings, job_id: int) -> None:
    with db.read() as session:
        job = session.get(Job, job_id)
    if job is None or job.status != JobStatus.queued.value:
        return
    try:
        queues.enqueue(settings, job.queue, job_id)
    except Exception as exc:  # noqa: BLE001 - the reaper puts it on the queue again once the queue is back
        log.warning("job %s: could not put it on the %s queue (%s); the reaper retries", job_id, job.queue, exc)


# ------------------------------------------------------------------------------------------------ people


def cancel_job(db: Database, job_id: int, user_id: int | None, role: Role | None) -> None:
    """Cancel a job: at once when queued, cooperatively (within seconds) when running.

    Owners and admins may cancel (``user_id=None``: the server's own CLI).
    """

    def tx(session: Session) -> None:
        job = lock_job(session, job_id)
        if job is None:
            raise NotFound(f"no job {job_id}")
        if user_id is not None and job.owner_id != user_id and role != Role.admin:
            raise Forbidden(f"job {job_id} belongs to another user: only its owner or an admin may cancel it")
        if job.status in FINISHED:
            raise Conflict(f"job {job_id} has already {job.status}")
        _cancel_one(session, job)
        cancel_children(session, job_id, f"its parent job {job_id} was cancelled")

    db.run_write(tx)


def _cancel_one(session: Session, job: Job, why: str = "") -> None:
    if job.status == JobStatus.queued.value:
        job.status, job.finished_at, job.message = JobStatus.cancelled.value, utcnow(), "cancelled before it started"
        add_lines(session, job, [LogLine(f"cancelled before it started{': ' + why if why else ''}", "warn")])
    elif job.status == JobStatus.running.value and not job.cancel_requested:
        job.cancel_requested = True
        job.message = "cancel requested"
        add_lines(session, job, [LogLine(f"cancel requested{' (' + why + ')' if why else ''}: the job stops at its "
                                         "next check", "warn")])


def cancel_children(session: Session, parent_id: int, why: str) -> None:
    """Cancel the unfinished shards of a job (inside the caller's transaction)."""
    for child in session.exec(select(Job).where(Job.parent_id == parent_id,
                                                col(Job.status).in_([JobStatus.queued.value,
                                                                     JobStatus.running.value]))).all():
        _cancel_one(session, child, why)


def _iso(t: dt.datetime | None) -> str | None:
    return t.isoformat() if t is not None else None


def job_dict(job: Job, owner: str | None = None, project: str | None = None,
             artifacts: Sequence[str] = ()) -> dict[str, Any]:
    return {
        "id": job.id, "kind": job.kind, "queue": job.queue, "status": job.status, "params": job.params,
        "owner": owner, "owner_id": job.owner_id, "project": project, "snapshot_id": job.snapshot_id,
        "progress": job.progress, "message": job.message, "error": job.error, "result": job.result,
        "cancel_requested": job.cancel_requested, "attempts": job.attempts, "max_attempts": job.max_attempts,
        "worker_id": job.worker_id, "heartbeat_at": _iso(job.heartbeat_at), "created_at": _iso(job.created_at),
        "started_at": _iso(job.started_at), "finished_at": _iso(job.finished_at), "log_lines": job.log_lines,
        "artifacts": list(artifacts), "finished": job.status in FINISHED,
        "parent_id": job.parent_id, "shard_key": job.shard_key,
    }


def _names(session: Session, jobs: Sequence[Job]) -> tuple[dict[int, str], dict[int, str], dict[int, list[str]]]:
    owners = {j.owner_id for j in jobs if j.owner_id is not None}
    projects = {j.project_id for j in jobs if j.project_id is not None}
    ids = [j.id for j in jobs]
    users = dict(session.exec(select(User.id, User.name).where(col(User.id).in_(owners))).all()) if owners else {}
    projs = dict(session.exec(select(Project.id, Project.name).where(col(Project.id).in_(projects))).all()) \
        if projects else {}
    arts: dict[int, list[str]] = {}
    if ids:
        for aid, jid in session.exec(select(Artifact.id, Artifact.job_id).where(col(Artifact.job_id).in_(ids))
                                     .order_by(Artifact.created_at)).all():
            arts.setdefault(jid, []).append(aid)
    return users, projs, arts


def list_jobs(db: Database, *, status: str | None = None, kind: str | None = None, project: str | None = None,
              owner_id: int | None = None, limit: int = 50, before: int | None = None,
              parent: int | None = None) -> list[dict[str, Any]]:
    """Newest first; ``before`` pages back (jobs with a smaller id). Shards are listed only with their
    ``parent`` (the job page shows them under it), so a sharded run is one row of the list."""
    if status is not None and status not in {s.value for s in JobStatus}:
        raise Invalid(f"status: {status!r} is not one of {', '.join(s.value for s in JobStatus)}")
    limit = max(1, min(int(limit), 500))
    with db.read() as session:
        q = select(Job).where(Job.parent_id == parent) if parent is not None else \
            select(Job).where(col(Job.parent_id).is_(None))
        if status:
            q = q.where(Job.status == status)
        if kind:
            q = q.where(Job.kind == kind)
        if owner_id is not None:
            q = q.where(Job.owner_id == owner_id)
        if project:
            pid = session.exec(select(Project.id).where(Project.name == project)).first()
            if pid is None:
                raise NotFound(f"no project {project!r}")
            q = q.where(Job.project_id == pid)
        if before is not None:
            q = q.where(Job.id < before)
        jobs = session.exec(q.order_by(col(Job.id).desc()).limit(limit)).all()
        users, projs, arts = _names(session, jobs)
    return [job_dict(j, users.get(j.owner_id), projs.get(j.project_id), arts.get(j.id, [])) for j in jobs]


def get_job(db: Database, job_id: int, *, log_after: int | None = 0, log_limit: int = 500) -> dict[str, Any]:
    """The job, its artifacts and its log lines after id ``log_after`` (None: no log)."""
    with db.read() as session:
        job = session.get(Job, job_id)
        if job is None:
            raise NotFound(f"no job {job_id}")
        users, projs, arts = _names(session, [job])
        out = job_dict(job, users.get(job.owner_id), projs.get(job.project_id), arts.get(job.id, []))
        out["shards"] = [{k: c[k] for k in ("id", "shard_key", "status", "progress", "message", "attempts",
                                            "worker_id", "error")}
                         for c in (job_dict(c) for c in session.exec(
                             select(Job).where(Job.parent_id == job_id).order_by(col(Job.id))).all())]
        if log_after is not None:
            rows = session.exec(
                select(JobLog).where(JobLog.job_id == job_id, JobLog.id > log_after)
                .order_by(col(JobLog.id)).limit(max(1, min(log_limit, 2000)))
            ).all()
            out["log"] = [{"id": r.id, "at": _iso(r.at), "level": r.level, "attempt": r.attempt, "text": r.text}
                          for r in rows]
            out["log_next"] = rows[-1].id if rows else log_after
    return out


def workers(db: Database, settings: Settings) -> list[dict[str, Any]]:
    """Workers seen recently: queues, GPUs, whether their heartbeat is fresh."""
    cfg = job_config(settings)
    now = utcnow()
    with db.read() as session:
        rows = session.exec(select(JobWorker).where(JobWorker.stopped_at.is_(None))  # type: ignore[union-attr]
                            .order_by(col(JobWorker.started_at).desc())).all()
        running = dict(session.exec(select(Job.worker_id, func.count()).where(Job.status == JobStatus.running.value)
                                    .group_by(Job.worker_id)).all())
    return [{"id": w.id, "host": w.host, "pid": w.pid, "queues": w.queues, "threads": w.threads, "gpus": w.gpus,
             "started_at": _iso(w.started_at), "heartbeat_at": _iso(w.heartbeat_at),
             "alive": (now - w.heartbeat_at).total_seconds() < cfg.stale_s, "running": int(running.get(w.id, 0))}
            for w in rows]


def gpu_worker_alive(db: Database, settings: Settings) -> bool:
    return any(w["alive"] and w["gpus"] > 0 and "gpu" in w["queues"] for w in workers(db, settings))


# ------------------------------------------------------------------------------------------------ reaper


def reap(db: Database, settings: Settings, now: dt.datetime | None = None) -> dict[str, list[int]]:
    """Requeue (or fail, or cancel) running jobs whose worker stopped heartbeating; re-send lost messages."""
    cfg = job_config(settings)
    now = now or utcnow()
    cutoff = now - dt.timedelta(seconds=cfg.stale_s)
    out: dict[str, list[int]] = {"requeued": [], "failed": [], "cancelled": [], "redispatched": []}

    def tx(session: Session) -> None:
        stale = session.exec(
            select(Job).where(Job.status == JobStatus.running.value, col(Job.heartbeat_at) < cutoff)
            .with_for_update(skip_locked=True)
        ).all()
        for job in stale:
            lost = (f"worker {job.worker_id} stopped sending heartbeats (last at "
                    f"{job.heartbeat_at.isoformat(timespec='seconds') if job.heartbeat_at else '?'})")
            if job.cancel_requested:
                job.status, job.finished_at, job.message = JobStatus.cancelled.value, now, "cancelled"
                add_lines(session, job, [LogLine(f"{lost}; the job was being cancelled: cancelled", "warn")])
                out["cancelled"].append(job.id)
            elif job.attempts >= job.max_attempts:
                msg = (f"{lost} during attempt {job.attempts} of {job.max_attempts}: no attempts left, "
                       f"the job failed")
                job.status, job.finished_at, job.error, job.message = JobStatus.failed.value, now, msg, msg[:500]
                add_lines(session, job, [LogLine(msg, "error")])
                out["failed"].append(job.id)
            else:
                job.status, job.worker_id, job.enqueued_at = JobStatus.queued.value, None, now
                job.message = "requeued after a lost worker"
                add_lines(session, job, [LogLine(
                    f"{lost} during attempt {job.attempts} of {job.max_attempts}: back on the queue; the next "
                    "attempt resumes from the job's checkpoint", "warn")])
                out["requeued"].append(job.id)
        # Workers that stopped heartbeating are gone (they never said so themselves); forget old ones.
        session.exec(update(JobWorker).where(col(JobWorker.heartbeat_at) < cutoff,
                                             JobWorker.stopped_at.is_(None))  # type: ignore[union-attr]
                     .values(stopped_at=now))
        session.exec(delete(JobWorker).where(col(JobWorker.stopped_at) < now - dt.timedelta(days=7)))

    db.run_write(tx)
    for job_id in out["requeued"]:
        _dispatch(db, settings, job_id)
    out["redispatched"] = _redispatch_lost(db, settings, now, cfg.stale_s)
    return out


def _redispatch_lost(db: Database, settings: Settings, now: dt.datetime, stale_s: float) -> list[int]:
    """Queued jobs that have waited a while and whose message is not in their queue: send it again.

    A message is lost when a worker died between taking it and claiming the job, or the enqueue after a requeue
    failed. A second message for a job is harmless: the claim of the first one to arrive wins.
    """
    cutoff = now - dt.timedelta(seconds=max(2 * stale_s, 10.0))
    with db.read() as session:
        waiting = session.exec(
            select(Job.id, Job.queue).where(Job.status == JobStatus.queued.value,
                                            col(Job.enqueued_at).is_not(None), col(Job.enqueued_at) < cutoff)
        ).all()
    if not waiting:
        return []
    sent: list[int] = []
    pending: dict[str, set[int]] = {}
    for job_id, queue in waiting:
        try:
            if queue not in pending:
                pending[queue] = queues.pending_job_ids(settings, queue)
            if job_id in pending[queue]:
                continue
            queues.enqueue(settings, queue, job_id)
        except Exception as exc:  # noqa: BLE001 - queue down: try again at the next round
            log.warning("reaper: cannot reach the %s queue (%s)", queue, exc)
            continue
        sent.append(job_id)

    def tx(session: Session) -> None:
        session.exec(update(Job).where(col(Job.id).in_(sent), Job.status == JobStatus.queued.value)
                     .values(enqueued_at=now))
        for job in session.exec(select(Job).where(col(Job.id).in_(sent))).all():
            add_lines(session, job, [LogLine("its queue message was lost: sent again", "warn")])

    if sent:
        db.run_write(tx)
    return sent
