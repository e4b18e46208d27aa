"""Page routes. The app factory includes `router`.

Pages are thin: the server checks the login and the role, then renders a Jinja2 template whose script reads
and writes everything through the JSON API (docs/ui.md). A page without a login redirects to /login?next=...;
a page for a higher role answers a 403 page (the API checks roles again on every call).
"""

from __future__ import annotations

import contextlib
import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

from fastapi import APIRouter, Request
from fastapi.responses import RedirectResponse, Response
from fastapi.templating import Jinja2Templates
from starlette.concurrency import run_in_threadpool
from starlette.staticfiles import StaticFiles
from starlette.types import Scope

from app.api.deps import OptionalUser, csrf_token, parse_id, resolve_user
from app.core import security
from app.models import Role
from app.services import projects as project_service
from app.services.errors import NotFound, ServiceError
from app.services.users import AuthUser

ROOT = Path(__file__).resolve().parents[2]
TEMPLATES_DIR = ROOT / "templates"
STATIC_DIR = ROOT / "static"

# Project names are URL ids; anything else in that path segment names no project (the API says the same).
PROJECT_RE = project_service.PROJECT_NAME_RE

templates = Jinja2Templates(directory=str(TEMPLATES_DIR))


def _asset_version() -> str:
    """Changes whenever a file under static/ changes, so `?v=` busts the browser cache after an upgrade."""
    digest = hashlib.sha256()
    for path in sorted(STATIC_DIR.rglob("*")):
        if path.is_file():
            stat = path.stat()
            digest.update(f"{path.relative_to(STATIC_DIR)}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    return digest.hexdigest()[:10]


templates.env.globals["asset_version"] = _asset_version()


class CachedStaticFiles(StaticFiles):
    """Static assets with a Cache-Control header: pages link them with ?v=<asset version>."""

    def file_response(self, full_path: Any, stat_result: Any, scope: Scope, status_code: int = 200) -> Response:
        response = super().file_response(full_path, stat_result, scope, status_code)
        # A versioned URL never changes content; an unversioned one (a typed URL) is revalidated soon.
        versioned = b"v=" in scope.get("query_string", b"")
        response.headers["Cache-Control"] = "public, max-age=31536000, immutable" if versioned else "public, max-age=300"
        return response


@dataclass(frozen=True)
class NavItem:
    key: str  # the `active` value of the pages it belongs to
    label: str
    href: str
    role: Role = Role.annotator  # shown only to users with at least this role


# Top-level links added by later areas (jobs, artifacts, rollouts); base.html shows them after Import.
NAV_ITEMS: list[NavItem] = []


def register_nav(key: str, label: str, href: str, role: Role = Role.annotator) -> None:
    """Add a link to the top navigation (idempotent by key): `register_nav("jobs", "Jobs", "/jobs", Role.researcher)`."""
    if all(item.key != key for item in NAV_ITEMS):
        NAV_ITEMS.append(NavItem(key, label, href, role))


router = APIRouter(include_in_schema=False)
# Reachable without a login: the login page needs its stylesheet and script.
router.mount("/static", CachedStaticFiles(directory=str(STATIC_DIR)), name="static")


def me_dict(user: AuthUser) -> dict[str, Any]:
    return {
        "id": user.id,
        "name": user.name,
        "role": user.role.value,
        "is_researcher": user.has_role(Role.researcher),
        "is_admin": user.has_role(Role.admin),
        "simulated": user.is_simulated,
    }


def render(
    request: Request,
    template: str,
    user: AuthUser | None,
    *,
    active: str = "",
    project: str | None = None,
    page_data: dict[str, Any] | None = None,
    status_code: int = 200,
    **context: Any,
) -> Response:
    me = me_dict(user) if user is not None else None
    data = {"project": project, "me": me, **(page_data or {})}
    ctx = {
        "me": me,
        "nav_items": [item for item in NAV_ITEMS if user is not None and user.has_role(item.role)],
        "csrf_token": csrf_token(request),
        "active": active,
        "project": project,
        "page_data": data,
        **context,
    }
    response = templates.TemplateResponse(request, template, ctx, status_code=status_code)
    # Pages carry the CSRF token and the user's name: never cache them.
    response.headers["Cache-Control"] = "no-store"
    return response


def login_redirect(request: Request) -> RedirectResponse:
    target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
    expired = "&expired=1" if request.cookies.get(security.SESSION_COOKIE) else ""
    return RedirectResponse(f"/login?next={quote(target, safe='/')}{expired}", status_code=303)


def forbidden(request: Request, user: AuthUser, role: Role) -> Response:
    return render(
        request,
        "error.html",
        user,
        status_code=403,
        status=403,
        title="Not allowed",
        message="Your account cannot open this page.",
        required_role=role.value,
    )


def not_found(request: Request, user: AuthUser | None, what: str) -> Response:
    return render(request, "error.html", user, status_code=404, status=404, title="Not found", message=what)


async def error_page(request: Request, status: int, message: str) -> Response:
    """An HTML error page for a browser (the API's error handler may answer unmatched page paths with it)."""
    user = getattr(request.state, "auth_user", None)
    titles = {403: "Not allowed", 404: "Not found"}
    return render(request, "error.html", user, status_code=status, status=status, title=titles.get(status, "Error"),
                  message=message)


async def not_found_page(request: Request) -> Response:
    """The 404 page for a page path that no route matches (create_app hands it to the error handlers)."""
    # No route ran, so nobody looked at the session yet: the page's header shows who is logged in
    # (a revoked token or the like: the page is shown without a user).
    with contextlib.suppress(ServiceError):
        await run_in_threadpool(resolve_user, request)
    return await error_page(request, 404, f"There is no page at {request.url.path[:200]}.")


def gate(request: Request, user: AuthUser | None, role: Role = Role.annotator) -> Response | None:
    """None when `user` may open the page, else the response to send instead (login redirect or 403 page)."""
    if user is None:
        return login_redirect(request)
    if not user.has_role(role):
        return forbidden(request, user, role)
    return None


def safe_next(raw: str | None) -> str:
    # Only a path on this site: "//host" and "/\host" would leave it.
    if not raw or not raw.startswith("/") or raw.startswith(("//", "/\\")) or raw.startswith("/login"):
        return "/projects"
    return raw


@router.get("/")
async def home(request: Request, user: OptionalUser) -> Response:
    return RedirectResponse("/projects" if user else "/login", status_code=303)


@router.get("/login")
async def login_page(request: Request, user: OptionalUser, next: str | None = None, expired: int = 0) -> Response:
    target = safe_next(next)
    if user is not None:
        return RedirectResponse(target, status_code=303)
    return render(request, "login.html", None, page_data={"next": target}, expired=bool(expired))


@router.get("/projects")
async def projects_page(request: Request, user: OptionalUser) -> Response:
    if (denied := gate(request, user)) is not None:
        return denied
    return render(request, "projects.html", user, active="projects", page_data={"target": "project"})


def _project_exists(request: Request, name: str) -> bool:
    if not PROJECT_RE.match(name):
        return False
    db = request.app.state.db
    with db.read() as session:
        try:
            project_service.get_project(session, name)
        except NotFound:
            return False
    return True


async def render_project_page(
    request: Request, user: AuthUser | None, project: str, template: str, active: str, role: Role = Role.annotator,
    **page_data: Any,
) -> Response:
    """A page of one project: the role gate, a 404 page for an unknown project, then the template (the other
    page modules use it for their project pages)."""
    if (denied := gate(request, user, role)) is not None:
        return denied
    if not await run_in_threadpool(_project_exists, request, project):
        return not_found(request, user, f"There is no project named {project!r}.")
    return render(request, template, user, active=active, project=project, page_data=page_data)


@router.get("/projects/{project}")
async def project_page(request: Request, user: OptionalUser, project: str) -> Response:
    return await render_project_page(request, user, project, "project.html", "projects")


@router.get("/projects/{project}/label")
async def label_page(request: Request, user: OptionalUser, project: str) -> Response:
    return await render_project_page(request, user, project, "label.html", "label")


@router.get("/projects/{project}/timeline")
async def timeline_page(request: Request, user: OptionalUser, project: str, episode: str | None = None) -> Response:
    # A malformed ?episode= opens the first episode that needs votes instead of answering a JSON error.
    chosen = parse_id(episode)
    return await render_project_page(request, user, project, "timeline.html", "timeline", episode=chosen)


@router.get("/projects/{project}/agreement")
async def agreement_page(request: Request, user: OptionalUser, project: str) -> Response:
    return await render_project_page(request, user, project, "agreement.html", "agreement", Role.researcher)


@router.get("/projects/{project}/settings")
async def settings_page(request: Request, user: OptionalUser, project: str) -> Response:
    return await render_project_page(request, user, project, "settings.html", "projects", Role.admin)


@router.get("/projects/{project}/quality")
async def quality_page(request: Request, user: OptionalUser, project: str) -> Response:
    return await render_project_page(request, user, project, "quality.html", "review", Role.researcher)


@router.get("/projects/{project}/review")
async def review_page(request: Request, user: OptionalUser, project: str) -> Response:
    return await render_project_page(request, user, project, "review.html", "review", Role.researcher)


@router.get("/review")
async def review_pick(request: Request, user: OptionalUser) -> Response:
    if (denied := gate(request, user, Role.researcher)) is not None:
        return denied
    return render(request, "projects.html", user, active="review", page_data={"target": "review"})


@router.get("/agreement")
async def agreement_pick(request: Request, user: OptionalUser) -> Response:
    if (denied := gate(request, user, Role.researcher)) is not None:
        return denied
    return render(request, "projects.html", user, active="agreement", page_data={"target": "agreement"})


@router.get("/import")
async def import_page(request: Request, user: OptionalUser, project: str | None = None) -> Response:
    if (denied := gate(request, user, Role.researcher)) is not None:
        return denied
    chosen = project if project and PROJECT_RE.match(project) else None
    return render(request, "import.html", user, active="import", page_data={"chosen": chosen})


@router.get("/users")
async def users_page(request: Request, user: OptionalUser) -> Response:
    if (denied := gate(request, user, Role.admin)) is not None:
        return denied
    return render(request, "users.html", user, active="users")


@router.get("/tokens")
async def tokens_page(request: Request, user: OptionalUser) -> Response:
    if (denied := gate(request, user)) is not None:
        return denied
    return render(request, "tokens.html", user, active="tokens")
