"""Pages of the job system and the artifact registry (researchers). Their scripts use /api/jobs and /api/artifacts.

    /jobs              start a job (form built from GET /api/jobs/kinds), workers, the job list (live)
    /jobs/{id}         progress bar, live log, cancel, the result (metrics, confusion plot, artifact links)
    /artifacts         artifacts grouped by snapshot, metrics side by side, downloads
    /artifacts/{id}    one artifact: metrics per class, studies, mapping, files
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from app.api.deps import OptionalUser, parse_id
from app.models import Artifact, Job, Role
from app.services.artifacts import ARTIFACT_ID_RE
from app.web.pages import PROJECT_RE, gate, not_found, register_nav, render

router = APIRouter(include_in_schema=False)
register_nav("jobs", "Jobs", "/jobs", Role.researcher)
register_nav("artifacts", "Artifacts", "/artifacts", Role.researcher)


def _exists(request: Request, model: type, key: int | str) -> bool:
    with request.app.state.db.read() as session:
        return session.get(model, key) is not None


@router.get("/jobs")
async def jobs_page(request: Request, user: OptionalUser, project: str | None = None) -> Response:
    if (denied := gate(request, user, Role.researcher)) is not None:
        return denied
    chosen = project if project and PROJECT_RE.match(project) else None
    return render(request, "jobs.html", user, active="jobs", page_data={"chosen": chosen, "refresh_s": 3})


@router.get("/jobs/{job_id}")
async def job_page(request: Request, user: OptionalUser, job_id: str) -> Response:
    if (denied := gate(request, user, Role.researcher)) is not None:
        return denied
    number = parse_id(job_id)
    if number is None or not await run_in_threadpool(_exists, request, Job, number):
        return not_found(request, user, f"There is no job {job_id[:40]!r}.")
    return render(request, "jobs_detail.html", user, active="jobs", page_data={"job_id": number}, job_id=number)


@router.get("/artifacts")
async def artifacts_page(request: Request, user: OptionalUser, project: str | None = None) -> Response:
    if (denied := gate(request, user, Role.researcher)) is not None:
        return denied
    chosen = project if project and PROJECT_RE.match(project) else None
    return render(request, "artifacts.html", user, active="artifacts", page_data={"chosen": chosen})


@router.get("/artifacts/{artifact_id}")
async def artifact_page(request: Request, user: OptionalUser, artifact_id: str) -> Response:
    if (denied := gate(request, user, Role.researcher)) is not None:
        return denied
    if not ARTIFACT_ID_RE.match(artifact_id) or not await run_in_threadpool(_exists, request, Artifact, artifact_id):
        return not_found(request, user, f"There is no artifact {artifact_id!r}.")
    return render(request, "artifacts_detail.html", user, active="artifacts",
                  page_data={"artifact_id": artifact_id}, artifact_id=artifact_id)
