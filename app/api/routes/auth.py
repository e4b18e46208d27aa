"""Login, logout, the caller's account and password change."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from app.api.deps import CurrentUser, DbDep, SettingsDep, check_same_origin, client_ip
from app.core import security
from app.schemas.common import Ok, errors
from app.schemas.users import LoginPublic, MePublic, PasswordChanged, UserPublic
from app.services import users as user_service
from app.services.errors import BadRequest

router = APIRouter(prefix="/api/auth", tags=["auth"])


class LoginBody(BaseModel):
    username: str = Field(max_length=64)
    password: str = Field(max_length=security.MAX_PASSWORD_LENGTH)


class PasswordBody(BaseModel):
    old_password: str = Field(max_length=security.MAX_PASSWORD_LENGTH)
    new_password: str = Field(max_length=security.MAX_PASSWORD_LENGTH)
    revoke_tokens: bool = Field(False, description="also revoke all your API tokens (scripts using them stop)")


def _set_cookie(response: Response, request: Request, raw: str, days: int) -> None:
    response.set_cookie(
        security.SESSION_COOKIE,
        raw,
        max_age=days * 86400,
        httponly=True,
        samesite="lax",
        secure=request.url.scheme == "https",
        path="/",
    )


async def _login_body(request: Request) -> LoginBody:
    # JSON for scripts and fetch(), form fields for a plain HTML form.
    ctype = request.headers.get("content-type", "")
    try:
        if ctype.startswith(("application/x-www-form-urlencoded", "multipart/form-data")):
            form = await request.form()
            return LoginBody(username=str(form.get("username", "")), password=str(form.get("password", "")))
        return LoginBody.model_validate(await request.json())
    except Exception:
        raise BadRequest("send {\"username\": ..., \"password\": ...} as JSON") from None


@router.post("/login", response_model=LoginPublic, responses=errors(400, 401, 403, 413, 429),
             openapi_extra={"requestBody": {"content": {"application/json": {"schema": LoginBody.model_json_schema()}}}})
async def login(request: Request, response: Response, db: DbDep, settings: SettingsDep) -> LoginPublic:
    """Start a session: sets the HttpOnly session cookie; send `csrf_token` back as X-CSRF-Token on writes.
    A browser's login from another site's page (its Origin or Referer) is refused with 403."""
    check_same_origin(request, settings)
    body = await _login_body(request)
    raw, user = await run_in_threadpool(
        user_service.login,
        db,
        body.username,
        body.password,
        ip=client_ip(request),
        user_agent=request.headers.get("user-agent", ""),
        session_days=settings.session_days,
        failures_allowed=settings.login_failures_allowed,
        window_s=settings.login_window_s,
    )
    _set_cookie(response, request, raw, settings.session_days)
    return LoginPublic(csrf_token=user.csrf_token, user=UserPublic.of(user))


@router.post("/logout", response_model=Ok, responses=errors(401, 403))
def logout(response: Response, user: CurrentUser, db: DbDep) -> Ok:
    if user.session_id is not None:
        user_service.logout(db, user.session_id)
    response.delete_cookie(security.SESSION_COOKIE, path="/")
    return Ok()


@router.get("/me", response_model=MePublic, responses=errors(401))
def me(user: CurrentUser) -> MePublic:
    return MePublic.of(user)


@router.post("/password", response_model=PasswordChanged, responses=errors(401, 403, 413, 422))
def change_password(
    body: PasswordBody, request: Request, response: Response, user: CurrentUser, db: DbDep, settings: SettingsDep
) -> PasswordChanged:
    """Change your password: every session of yours ends; a session login gets a fresh one. Your API tokens keep
    working unless `revoke_tokens` is true; the answer says how many were revoked and how many are still active."""
    check_same_origin(request, settings)
    tokens = user_service.change_password(db, user.id, body.old_password, body.new_password,
                                          revoke_tokens=body.revoke_tokens)
    out = PasswordChanged(csrf_token=None, tokens_revoked=tokens.revoked, tokens_active=tokens.active)
    if user.via != "session":
        return out
    raw, fresh = user_service.start_session(
        db, user.id, ip=client_ip(request), user_agent=request.headers.get("user-agent", ""),
        session_days=settings.session_days,
    )
    _set_cookie(response, request, raw, settings.session_days)
    return out.model_copy(update={"csrf_token": fresh.csrf_token})
