"""The machine-suggestion page of a project (researchers). Its script (static/js/suggester.js) uses
/api/projects/{project}/suggester, /api/projects/{project}/suggestions and /api/artifacts.

    /projects/{project}/suggester   attach a classifier artifact, when annotators see it, the queue order,
                                    active learning (retrain every N new consensus labels), the suggestions
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response

from app.api.deps import OptionalUser
from app.models import Role
from app.web.pages import render_project_page

router = APIRouter(include_in_schema=False)


@router.get("/projects/{project}/suggester")
async def suggester_page(request: Request, user: OptionalUser, project: str) -> Response:
    return await render_project_page(request, user, project, "suggester.html", "projects", Role.researcher)
