"""FastAPI dependencies (Annotated): settings, database, who is asking, CSRF and role checks.

Route and page code uses:
    SettingsDep, DbDep                 the app's Settings and Database
    OptionalUser                       AuthUser or None (pages: redirect to /login yourselves)
    CurrentUser                        AuthUser, else 401 {"detail": ...}
    ResearcherUser, AdminUser          AuthUser with at least that role, else 403
    csrf_token(request) -> str | None  the session's CSRF token, to put in pages (send back as X-CSRF-Token)

A request with a session cookie that changes state (POST, PUT, PATCH, DELETE) must carry the session's CSRF token
in the X-CSRF-Token header, else 403. Bearer-token requests are exempt: a browser
never adds the Authorization header by itself.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request

from app.core import security
from app.core.config import Settings
from app.core.db import Database
from app.models import Role
from app.services import users as user_service
from app.services.errors import Forbidden, NotAuthenticated
from app.services.users import AuthUser

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


# Trivial dependencies are `async`: a plain function would cost a thread-pool round trip per request.
async def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


async def get_db(request: Request) -> Database:
    return request.app.state.db


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
DbDep = Annotated[Database, Depends(get_db)]


def _bearer(request: Request) -> str | None:
    header = request.headers.get("authorization", "")
    scheme, _, value = header.partition(" ")
    if scheme.lower() == "bearer" and value.strip():
        return value.strip()
    return None


def resolve_user(request: Request) -> AuthUser | None:
    """Who is asking, from a Bearer token or the session cookie; checks CSRF for cookie writes.

    A plain function: FastAPI runs it in the thread pool, so the DB lookup never blocks the event loop.
    Cached on the request, so pages and routes can depend on it several times.
    """
    if hasattr(request.state, "auth_user"):
        return request.state.auth_user
    db: Database = request.app.state.db
    user: AuthUser | None = None
    bearer = _bearer(request)
    if bearer is not None:
        user = user_service.user_for_token(db, bearer)
        if user is None:
            raise NotAuthenticated("invalid or revoked API token")
    else:
        raw = request.cookies.get(security.SESSION_COOKIE)
        if raw:
            user = user_service.user_for_session(db, raw)
        unsafe = request.method not in SAFE_METHODS
        if user is not None and unsafe and not security.same(request.headers.get(security.CSRF_HEADER), user.csrf_token):
            raise Forbidden("missing or wrong CSRF token (send the X-CSRF-Token header)")
    request.state.auth_user = user
    return user


async def require_user(user: Annotated[AuthUser | None, Depends(resolve_user)]) -> AuthUser:
    if user is None:
        raise NotAuthenticated("log in first")
    return user


OptionalUser = Annotated[AuthUser | None, Depends(resolve_user)]
CurrentUser = Annotated[AuthUser, Depends(require_user)]


def require_role(role: Role):  # type: ignore[no-untyped-def]
    async def check(user: CurrentUser) -> AuthUser:
        if not user.has_role(role):
            raise Forbidden(f"this needs the {role.value} role")
        return user

    check.__name__ = f"require_{role.value}"
    return check


ResearcherUser = Annotated[AuthUser, Depends(require_role(Role.researcher))]
AdminUser = Annotated[AuthUser, Depends(require_role(Role.admin))]


def csrf_token(request: Request) -> str | None:
    """The CSRF token of the request's session (None without a session login)."""
    user = getattr(request.state, "auth_user", None)
    if user is not None and user.csrf_token:
        return user.csrf_token
    raw = request.cookies.get(security.SESSION_COOKIE)
    return security.csrf_for(raw) if raw else None


# Path ids checked before anything else: a malformed one (e.g. "../x") names nothing, so the answer is 404.
ProjectName = Annotated[str, Path(pattern=r"^[a-z0-9][a-z0-9_-]{0,63}$", description="project name")]
SnapshotId = Annotated[str, Path(pattern=r"^snap-[0-9a-f]{16}$")]
RowId = Annotated[int, Path(ge=1, le=2**62)]  # frame, episode, user and token ids


def client_ip(request: Request) -> str:
    return request.client.host if request.client else "unknown"
