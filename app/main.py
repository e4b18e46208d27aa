"""The web app factory: `create_app(settings)` migrates the database and wires the API, pages and static files."""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator

import anyio.to_thread
from fastapi import FastAPI

from app.api.errors import ERROR_RESPONSES, install_error_handlers, install_openapi
from app.api.limits import BodyLimits
from app.api.routes import (
    artifacts,
    auth,
    docs,
    episodes,
    exports,
    frames,
    health,
    imports,
    jobs,
    policies,
    projects,
    quality,
    review,
    rollouts,
    snapshots,
    suggestions,
    tokens,
    users,
)
from app.core.config import Settings, get_settings
from app.core.db import get_database, migrate
from app.web.pages import not_found_page
from app.web.pages import router as pages_router
from app.web.pages_jobs import router as jobs_pages_router
from app.web.pages_rollouts import router as rollouts_pages_router
from app.web.pages_suggest import router as suggest_pages_router

_SECURITY_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"same-origin"),
    (b"content-security-policy", b"frame-ancestors 'none'; object-src 'none'; base-uri 'self'"),
]


class SecurityHeaders:
    """Plain ASGI middleware (cheaper than BaseHTTPMiddleware on the hot path)."""

    def __init__(self, app) -> None:  # type: ignore[no-untyped-def]
        self.app = app

    async def __call__(self, scope, receive, send) -> None:  # type: ignore[no-untyped-def]
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message) -> None:  # type: ignore[no-untyped-def]
            if message["type"] == "http.response.start":
                names = {k.lower() for k, _ in message.get("headers", [])}
                extra = [(k, v) for k, v in _SECURITY_HEADERS if k not in names]
                message = {**message, "headers": [*message.get("headers", []), *extra]}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def _routers() -> list:
    return [
        auth.router,
        users.router,
        tokens.router,
        projects.router,
        projects.presets_router,
        episodes.router,
        frames.router,
        review.router,
        quality.router,
        imports.router,
        exports.router,
        snapshots.router,
        jobs.router,
        artifacts.router,
        policies.router,
        rollouts.router,
        suggestions.router,
        docs.router,
        health.router,
    ]


@contextlib.asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    # The routes' blocking work (sync endpoints, run_in_threadpool) shares anyio's default limiter.
    anyio.to_thread.current_default_thread_limiter().total_tokens = app.state.settings.threads_per_process
    yield


def create_app(settings: Settings | None = None, *, run_migrations: bool = True) -> FastAPI:
    settings = settings or get_settings()
    if run_migrations:
        migrate(settings)
    app = FastAPI(
        title="DASIP studio",
        description="Multi-annotator labelling of robot frames, difficulty classifiers, adaptive SIP policies.",
        docs_url=None,  # served at /api/docs behind login instead
        redoc_url=None,
        openapi_url=None,
        responses=ERROR_RESPONSES,
        lifespan=_lifespan,
    )
    app.state.settings = settings
    app.state.db = get_database(settings)
    install_error_handlers(app, not_found_page=not_found_page)
    install_openapi(app)
    for router in _routers():
        app.include_router(router)
    app.include_router(pages_router)
    app.include_router(jobs_pages_router)
    app.include_router(rollouts_pages_router)
    app.include_router(suggest_pages_router)
    # Added last = outermost: forwarded headers first, then the security headers on every answer (the body
    # limits' own 401/403/413 included).
    app.add_middleware(BodyLimits)
    app.add_middleware(SecurityHeaders)
    if settings.trusted_proxies:
        from uvicorn.middleware.proxy_headers import ProxyHeadersMiddleware

        app.add_middleware(ProxyHeadersMiddleware, trusted_hosts=list(settings.trusted_proxies))
    return app


def served_app() -> FastAPI:
    """The app of one `dasip serve --workers N` process (a uvicorn factory): the settings come from the same
    DASIP_* environment as the supervisor's, which has migrated the database already."""
    return create_app(get_settings(), run_migrations=False)
