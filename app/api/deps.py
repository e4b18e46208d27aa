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

import re
from typing import Annotated
from urllib.parse import urlsplit

from fastapi import Depends, Path, Request
from pydantic import BeforeValidator
from starlette.concurrency import run_in_threadpool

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


def _check_csrf(request: Request, user: AuthUser | None) -> None:
    if user is not None and request.method not in SAFE_METHODS and user.via == "session" and not security.same(
        request.headers.get(security.CSRF_HEADER), user.csrf_token
    ):
        raise Forbidden("missing or wrong CSRF token (send the X-CSRF-Token header)")


def resolve_user(request: Request) -> AuthUser | None:
    """Who is asking, from a Bearer token or the session cookie; checks CSRF for cookie writes.

    A plain function (it may query the database): callers run it in the thread pool. Cached on the request, so
    pages and routes can depend on it several times.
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
        _check_csrf(request, user)
    request.state.auth_user = user
    return user


async def resolve_user_dep(request: Request) -> AuthUser | None:
    """`resolve_user` as a dependency: a login this process verified a moment ago (app.core.auth_cache) is
    answered on the event loop; anything else goes to the database in the thread pool."""
    if hasattr(request.state, "auth_user"):
        return request.state.auth_user
    db: Database = request.app.state.db
    bearer = _bearer(request)
    if bearer is not None:
        user = user_service.cached_token_user(db, bearer)
    else:
        raw = request.cookies.get(security.SESSION_COOKIE)
        user = user_service.cached_session_user(db, raw) if raw else None
    if user is None:
        return await run_in_threadpool(resolve_user, request)
    _check_csrf(request, user)
    request.state.auth_user = user
    return user


async def require_user(user: Annotated[AuthUser | None, Depends(resolve_user_dep)]) -> AuthUser:
    if user is None:
        raise NotAuthenticated("log in first")
    return user


OptionalUser = Annotated[AuthUser | None, Depends(resolve_user_dep)]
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
# Ids are INTEGER columns: 32 bits on PostgreSQL (SQLite's take 64). A larger id names nothing; sent to the
# database it would be an overflow error (a 500), so it is refused before.
MAX_ID = 2**31 - 1
_DIGITS = re.compile(r"[0-9]+")


def _plain_digits(value: object) -> object:
    # Query and path values arrive as text; pydantic would also read "1.0", "+5" and " 5" as numbers.
    if isinstance(value, str) and not _DIGITS.fullmatch(value):
        raise ValueError("must be a whole number written in digits")
    return value


def parse_id(text: str | None) -> int | None:
    """An id from a page's path or query: plain digits from 1 to MAX_ID, else None (str.isdigit() also takes
    "²", which int() refuses)."""
    if not text or not _DIGITS.fullmatch(text) or len(text) > 10:
        return None
    value = int(text)
    return value if 1 <= value <= MAX_ID else None


PlainInt = BeforeValidator(_plain_digits)  # put it in the Annotated[int, ...] of every integer query/path value
RowId = Annotated[int, Path(ge=1, le=MAX_ID), PlainInt]  # frame, episode, user and token ids
JobId = Annotated[int, Path(ge=1, le=MAX_ID, description="job id"), PlainInt]


def client_ip(request: Request) -> str:
    """The TCP peer; the forwarded client only when the peer is in DASIP_TRUSTED_PROXIES (see app.main)."""
    return request.client.host if request.client else "unknown"


def check_same_origin(request: Request, settings: Settings) -> None:
    """Refuse a cookie-setting POST sent by another site's page (login CSRF: a hidden form on evil.example would
    log the victim's browser into the attacker's account, and what the victim labels goes to that account).

    Browsers name the sending page's origin in `Origin` (or at least `Referer`); it must be this server (the
    request's Host) or one of DASIP_ORIGINS. Scripts send neither header and pass: they hold their own cookies.
    """
    origin = request.headers.get("origin")
    if origin is None:
        referer = request.headers.get("referer")
        if not referer:
            return
        parts = urlsplit(referer)
        origin = f"{parts.scheme}://{parts.netloc}"
    origin = origin.strip().rstrip("/").lower()
    host = request.headers.get("host", "").strip().lower()
    netloc = urlsplit(origin).netloc if origin != "null" else ""
    if (netloc and netloc == host) or origin in {o.lower() for o in settings.origins}:
        return
    raise Forbidden("cross-site request refused: the Origin is not this studio (add it to DASIP_ORIGINS if a "
                    "proxy changes the Host header)")
