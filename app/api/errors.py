"""Every error leaves as JSON {"detail": "<message>"}; a traceback never reaches a client.

A browser asking for a page path that no route matches gets an HTML 404 page instead: its renderer belongs to
the web pages (a layer above this one), so ``create_app`` hands it in.

That body is `app.schemas.common.ErrorOut` in the OpenAPI schema: each route declares the 4xx statuses it can
answer with `errors(...)`, and `ERROR_RESPONSES` (every operation) the 5xx ones. FastAPI's own validation-error
array is never sent, so it is declared nowhere. A message is cut to `DETAIL_MAX` characters: messages quote what
the client sent, and that must not come back unbounded.
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable
from urllib.parse import quote

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, RedirectResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.schemas.common import SERVER_ERRORS
from app.services.errors import NotAuthenticated, ServiceError, Throttled

log = logging.getLogger("app.api")

PageRenderer = Callable[[Request], Awaitable[Response]]
DETAIL_MAX = 1000


ERROR_RESPONSES = SERVER_ERRORS
_VALIDATION_REF = "#/components/schemas/HTTPValidationError"


def install_openapi(app: FastAPI) -> None:
    """The app's OpenAPI schema without FastAPI's validation-error array (never sent: a bad path id answers
    404, any other bad value 422 with the ErrorOut body, which the routes declare)."""
    plain = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = plain()
            for ops in schema.get("paths", {}).values():
                for op in ops.values():
                    answers = op.get("responses", {})
                    body = answers.get("422", {}).get("content", {}).get("application/json", {})
                    if body.get("schema", {}).get("$ref") == _VALIDATION_REF:
                        del answers["422"]
            for name in ("HTTPValidationError", "ValidationError"):
                schema.get("components", {}).get("schemas", {}).pop(name, None)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _short(message: str) -> str:
    return message if len(message) <= DETAIL_MAX else message[: DETAIL_MAX - 1] + "…"


def _wants_page(request: Request) -> bool:
    # /api/docs is a page a browser opens from the user menu: it gets the login redirect too
    return (
        (not request.url.path.startswith("/api/") or request.url.path == "/api/docs")
        and request.method == "GET"
        and "text/html" in request.headers.get("accept", "")
    )


def _validation_message(exc: RequestValidationError) -> tuple[int, str]:
    errors = exc.errors()
    # A malformed id in the path (e.g. "../etc/passwd" where an int belongs) names nothing that exists: 404.
    for err in errors:
        loc = err.get("loc") or ()
        if loc and loc[0] == "path":
            return 404, f"no such {loc[-1]}"
    parts = []
    for err in errors[:5]:
        if err.get("type") == "json_invalid":  # its loc is (body, character offset): say what it means
            loc = err.get("loc") or ()
            at = f" at character {loc[-1]}" if len(loc) > 1 else ""
            parts.append(f"body: not valid JSON{at}")
            continue
        loc = [str(p) for p in (err.get("loc") or ()) if p not in ("body", "query")]
        where = ".".join(loc) or "request"
        parts.append(f"{where}: {err.get('msg', 'invalid')}")
    return 422, "; ".join(parts) or "invalid request"


def install_error_handlers(app: FastAPI, not_found_page: PageRenderer | None = None) -> None:
    """The JSON error handlers; ``not_found_page`` answers a browser's GET of an unknown page path (else JSON)."""

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> Response:
        if isinstance(exc, NotAuthenticated) and _wants_page(request):
            return RedirectResponse(f"/login?next={quote(request.url.path)}", status_code=303)
        headers = {"Retry-After": str(exc.retry_after)} if isinstance(exc, Throttled) else None
        if isinstance(exc, NotAuthenticated):
            headers = {"WWW-Authenticate": "Bearer"}
        return JSONResponse({"detail": _short(exc.message)}, status_code=exc.status, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request: Request, exc: RequestValidationError) -> Response:
        status, message = _validation_message(exc)
        return JSONResponse({"detail": _short(message)}, status_code=status)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        detail = exc.detail if isinstance(exc.detail, str) else "error"
        if exc.status_code == 404 and detail == "Not Found":
            if not_found_page is not None and _wants_page(request):
                # A browser asked for a page path that matches no route: the studio's 404 page, not JSON.
                return await not_found_page(request)
            detail = "not found"
        return JSONResponse({"detail": _short(detail)}, status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> Response:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse({"detail": "internal error (logged on the server)"}, status_code=500)
