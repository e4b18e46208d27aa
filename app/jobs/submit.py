"""Submitting a job: its kind's parameters checked, the row inserted (queued), the message put on its queue.

Apart from app.jobs.service because it needs the kinds (app.jobs.kinds), and the kinds' runners use the
job-row functions of app.jobs.service (through JobContext): submit sits above both.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel
from sqlmodel import Session

from app.core.config import Settings
from app.core.db import Database
from app.jobs import queues, service
from app.jobs.config import job_config
from app.jobs.kinds import get_kind
from app.jobs.registry import Prepared, SubmitContext, check_params
from app.models import Job, utcnow
from app.services.errors import Invalid, ServiceError

MAX_ATTEMPTS_LIMIT = 20


class QueueUnavailable(ServiceError):
    """The job could not be put on its queue (Redis down, queue file unwritable)."""

    status = 503


def submit_job(
    db: Database,
    settings: Settings,
    kind_name: str,
    params: Any,
    *,
    owner_id: int | None,
    via: str = "api",
    max_attempts: int | None = None,
    enqueue: bool = True,
) -> int:
    """Check the params, insert the job (queued) and put its message on the queue; returns the job id.

    ``enqueue=False`` leaves the message out (``dasip train --inline`` runs the job in its own process).
    """
    kind = get_kind(kind_name)
    checked = check_params(kind, params, via)
    ctx = SubmitContext(db=db, settings=settings, user_id=owner_id, via=via)
    prepared = kind.prepare(checked, ctx) if kind.prepare is not None else Prepared(checked, kind.queue)
    stored = prepared.params.model_dump(mode="json") if isinstance(prepared.params, BaseModel) else prepared.params
    if prepared.queue not in queues.QUEUES:
        raise Invalid(f"params.queue: {prepared.queue!r} is not a queue ({', '.join(queues.QUEUES)})")
    cfg = job_config(settings)
    attempts = max_attempts if max_attempts is not None else (kind.max_attempts or cfg.max_attempts)
    if isinstance(attempts, bool) or not isinstance(attempts, int) or not 1 <= attempts <= MAX_ATTEMPTS_LIMIT:
        raise Invalid(f"max_attempts: must be an integer from 1 to {MAX_ATTEMPTS_LIMIT}, got {attempts!r}")

    def tx(session: Session) -> int:
        job = Job(kind=kind.name, queue=prepared.queue, params=stored, owner_id=owner_id,
                  project_id=prepared.project_id, snapshot_id=prepared.snapshot_id, max_attempts=attempts,
                  message="queued" if enqueue else "created", enqueued_at=utcnow() if enqueue else None)
        session.add(job)
        session.flush()
        where = f"on the {prepared.queue} queue" if enqueue else "to run inline"
        lines = [service.LogLine(f"{kind.name} job created {where} (via {via})"),
                 *(service.LogLine(n) for n in prepared.notes)]
        service.add_lines(session, job, lines, attempt=0)
        return int(job.id)

    job_id = db.run_write(tx)
    if enqueue:
        try:
            queues.enqueue(settings, prepared.queue, job_id)
        except Exception as exc:  # the queue storage is down: say so instead of leaving a job nobody will run
            message = f"could not put the job on the {prepared.queue} queue ({type(exc).__name__}: {exc})"
            service.fail_unclaimed(db, job_id, message)
            raise QueueUnavailable(f"job {job_id}: {message}") from None
    return job_id
