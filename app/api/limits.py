"""Request bodies: an upload's sender is checked before a byte of it is read, and no body outgrows its limit.

`BodyLimits` is a plain ASGI middleware in front of the routes, because FastAPI reads and parses a form body
before any dependency (the login or role check) runs: without it, anybody could make the server spool a
2 GiB upload to disk only to answer 401 afterwards.

- Upload routes (`UPLOAD_ROUTES`, every route that takes a multipart file): the caller's login, CSRF token and
  role are checked first; 401/403 leave the body unread. The body may be `DASIP_UPLOAD_MAX_BYTES` plus
  `UPLOAD_ENVELOPE` (the multipart boundaries and small form fields around the file); the file itself is held to
  `DASIP_UPLOAD_MAX_BYTES` by the import service.
- Every other route: at most `DASIP_BODY_MAX_BYTES` (1 MiB by default; JSON bodies and login forms).

A `Content-Length` over the limit is refused with 413 before reading. A body without one (chunked) is counted
as it arrives and cut off at the limit: the client gets 413 and the route sees a disconnect.
"""

from __future__ import annotations

import json
import re
from typing import Any

from starlette.concurrency import run_in_threadpool
from starlette.requests import Request

from app.models import Role
from app.services.errors import Forbidden, NotAuthenticated, ServiceError

UPLOAD_ENVELOPE = 1024 * 1024

# (method, path pattern) -> the role an uploader needs. tests/app/test_security_body.py checks that every route
# whose OpenAPI request body is multipart is listed here.
UPLOAD_ROUTES: dict[tuple[str, re.Pattern[str]], Role] = {
    ("POST", re.compile(r"^/api/projects/[^/]+/imports$")): Role.researcher,
}

Message = dict[str, Any]


def upload_role(method: str, path: str) -> Role | None:
    """The role an upload route needs, or None when (method, path) is not an upload route."""
    for (route_method, pattern), role in UPLOAD_ROUTES.items():
        if method == route_method and pattern.match(path):
            return role
    return None


def _check_uploader(scope: dict, role: Role) -> None:
    """Raise NotAuthenticated / Forbidden unless the caller may upload here (resolve_user also checks CSRF)."""
    from app.api.deps import resolve_user

    user = resolve_user(Request(scope))
    if user is None:
        raise NotAuthenticated("log in first")
    if not user.has_role(role):
        raise Forbidden(f"this needs the {role.value} role")


async def _answer(send: Any, status: int, detail: str, headers: list[tuple[bytes, bytes]] | None = None) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({
        "type": "http.response.start",
        "status": status,
        # The body is left unread: tell the client this connection ends here.
        "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"), *(headers or [])],
    })
    await send({"type": "http.response.body", "body": body})


class BodyLimits:
    """Pure ASGI middleware (see the module docstring); reads its limits from `app.state.settings` per request."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        settings = scope["app"].state.settings
        role = upload_role(scope["method"], scope["path"])
        if role is not None:
            try:
                await run_in_threadpool(_check_uploader, scope, role)
            except ServiceError as exc:
                extra = [(b"www-authenticate", b"Bearer")] if isinstance(exc, NotAuthenticated) else None
                await _answer(send, exc.status, exc.message, extra)
                return
            limit = settings.upload_max_bytes + UPLOAD_ENVELOPE
            what = f"upload larger than the limit of {settings.upload_max_bytes} bytes"
        else:
            limit = settings.body_max_bytes
            what = f"request body larger than the limit of {limit} bytes"

        declared = _content_length(scope)
        if declared is not None and declared > limit:
            await _answer(send, 413, what)
            return

        received = 0
        cut_off = False  # the body passed the limit: the route only sees a disconnect from now on
        answered = False  # this middleware sent the 413; whatever the route sends afterwards is dropped
        started = False

        async def limited_receive() -> Message:
            nonlocal received, cut_off, answered
            if cut_off:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    cut_off = True
                    if not started:
                        answered = True
                        await _answer(send, 413, what)
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if answered:
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        await self.app(scope, limited_receive, guarded_send)


def _content_length(scope: dict) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            text = value.decode("latin-1").strip()
            return int(text) if text.isdigit() else None  # the server refuses a malformed one itself
    return None
