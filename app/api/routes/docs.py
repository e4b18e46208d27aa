"""The OpenAPI schema and a self-contained page that lists it (no CDN: Swagger UI is not bundled locally)."""

from __future__ import annotations

import html

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from app.api.deps import CurrentUser

router = APIRouter(prefix="/api", tags=["docs"])


@router.get("/openapi.json", include_in_schema=False)
def openapi_json(request: Request, _user: CurrentUser) -> dict:
    return request.app.openapi()


@router.get("/docs", include_in_schema=False, response_class=HTMLResponse)
def docs_page(request: Request, _user: CurrentUser) -> HTMLResponse:
    schema = request.app.openapi()
    rows = []
    for path, ops in sorted(schema.get("paths", {}).items()):
        for method, op in ops.items():
            params = ", ".join(p["name"] for p in op.get("parameters", []))
            doc = op.get("description") or op.get("summary") or ""
            rows.append(
                f"<tr><td><b>{html.escape(method.upper())}</b></td><td><code>{html.escape(path)}</code></td>"
                f"<td>{html.escape(params)}</td><td>{html.escape(doc)}</td></tr>"
            )
    body = (
        "<!doctype html><html><head><meta charset='utf-8'><title>DASIP studio API</title>"
        "<link rel='icon' href='/static/img/favicon.svg' type='image/svg+xml'>"
        "<style>body{font-family:sans-serif;margin:2em}td{border-bottom:1px solid #ddd;padding:4px 8px;"
        "vertical-align:top}</style></head><body><p><a href='/projects'>&larr; back to the studio</a></p>"
        "<h1>DASIP studio API</h1>"
        "<p>JSON schema: <a href='/api/openapi.json'>/api/openapi.json</a>. Scripts send "
        "<code>Authorization: Bearer &lt;token&gt;</code>; browser sessions send <code>X-CSRF-Token</code> on writes. "
        "Errors: <code>{\"detail\": \"message\"}</code>.</p>"
        f"<table><tr><th>method</th><th>path</th><th>parameters</th><th>what</th></tr>{''.join(rows)}</table>"
        "</body></html>"
    )
    return HTMLResponse(body)
