"""GET /api/health: is this server process able to work, for a proxy, a load balancer or a person on call.

The one route besides the login that needs no account: probes carry no credentials. So it tells only what a
probe needs and nothing about the data or the machines: whether the database answers, whether the job queue's
storage answers, how many job workers sent a heartbeat lately and how old the newest one is. No names, hosts,
versions, counts of users or projects, nor error texts (those go to the server's log).

503 when the database does not answer (this process cannot serve anything); 200 otherwise, with `status`
"degraded" when the queue does not answer or no job worker is alive (labelling works, jobs wait). The answer is
computed at most once a second per process, so probing it costs the database next to nothing.
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
import time
from typing import Literal

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from sqlalchemy import text
from starlette.concurrency import run_in_threadpool

from app.core.config import Settings
from app.core.db import Database
from app.jobs import queues
from app.jobs import service as job_service

router = APIRouter(prefix="/api", tags=["health"])
log = logging.getLogger(__name__)
CACHE_S = 1.0
Check = Literal["ok", "unreachable"]


class HealthOut(BaseModel):
    status: Literal["ok", "degraded", "down"] = Field(
        description="ok; degraded: the queue does not answer or no job worker is alive; down: no database")
    database: Check
    queue: Check
    job_workers: int = Field(description="job workers whose heartbeat is fresh (DASIP_JOB_STALE_S)")
    heartbeat_age_s: float | None = Field(description="seconds since the newest heartbeat of a live job worker")


def _check(what: str, fn) -> bool:  # type: ignore[no-untyped-def]
    try:
        fn()
        return True
    except Exception:  # noqa: BLE001 - any failure means "does not answer"; the reason goes to the log only
        log.exception("health: the %s does not answer", what)
        return False


def _measure(db: Database, settings: Settings) -> HealthOut:
    def ping() -> None:
        with db.read() as session:
            session.execute(text("SELECT 1")).scalar()

    database = _check("database", ping)
    queue = _check("job queue", lambda: queues.get_queue(settings, "cpu").pending_count())
    alive: list[dict] = []
    if database:
        _check("job worker list", lambda: alive.extend(w for w in job_service.workers(db, settings) if w["alive"]))
    now = dt.datetime.now(dt.UTC)
    beats = [dt.datetime.fromisoformat(w["heartbeat_at"]) for w in alive if w["heartbeat_at"]]
    ages = [(now - (b if b.tzinfo else b.replace(tzinfo=dt.UTC))).total_seconds() for b in beats]
    status = "down" if not database else "ok" if queue and alive else "degraded"
    return HealthOut(status=status, database="ok" if database else "unreachable",
                     queue="ok" if queue else "unreachable", job_workers=len(alive),
                     heartbeat_age_s=round(max(0.0, min(ages)), 1) if ages else None)


_lock = threading.Lock()


def _cached(state) -> HealthOut:  # type: ignore[no-untyped-def]
    with _lock:  # one measurement at a time; the others wait for it and share it
        last = getattr(state, "health", None)
        if last is None or time.monotonic() - last[0] > CACHE_S:
            last = state.health = (time.monotonic(), _measure(state.db, state.settings))
        return last[1]


@router.get("/health", response_model=HealthOut, responses={503: {"model": HealthOut, "description": "no database"}})
async def health(request: Request) -> JSONResponse:
    """Database, job queue and job workers, without login (see the module docstring for what it reveals)."""
    out = await run_in_threadpool(_cached, request.app.state)
    return JSONResponse(out.model_dump(), status_code=503 if out.status == "down" else 200)
