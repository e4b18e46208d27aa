"""Pages of the adaptive runtime (researchers). Their script (static/js/rollouts.js) uses /api/policies,
/api/rollouts, /api/artifacts and /api/jobs.

    /rollouts            start a rollout, a calibration or a policy training; the checkpoints; the runs so far
    /rollouts/{job id}   one rollout's result (tables, plots, videos, downloads) or a calibration's evidence
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from app.api.deps import OptionalUser, parse_id
from app.models import Job, Role
from app.services.rollouts import KINDS
from app.web.pages import gate, not_found, register_nav, render

router = APIRouter(include_in_schema=False)
register_nav("rollouts", "Rollouts", "/rollouts", Role.researcher)


def _kind(request: Request, job_id: int) -> str | None:
    with request.app.state.db.read() as session:
        job = session.get(Job, job_id)
    return None if job is None else job.kind


@router.get("/rollouts")
async def rollouts_page(request: Request, user: OptionalUser) -> Response:
    if (denied := gate(request, user, Role.researcher)) is not None:
        return denied
    return render(request, "rollouts.html", user, active="rollouts", page_data={"refresh_s": 3})


@router.get("/rollouts/{job_id}")
async def rollout_page(request: Request, user: OptionalUser, job_id: str) -> Response:
    if (denied := gate(request, user, Role.researcher)) is not None:
        return denied
    number = parse_id(job_id)
    kind = None if number is None else await run_in_threadpool(_kind, request, number)
    if kind not in KINDS:
        return not_found(request, user, f"There is no rollout or calibration job {job_id[:40]!r}.")
    return render(request, "rollout_detail.html", user, active="rollouts",
                  page_data={"job_id": number, "kind": kind}, job_id=number, kind=kind)
