"""A malformed JSON body is a 422 that says so (not pydantic's bare "1: JSON decode error")."""

from __future__ import annotations

from tests.app.conftest import client_for


def test_malformed_json_body_is_named(app, tokens) -> None:  # type: ignore[no-untyped-def]
    client = client_for(app, tokens["admin"])
    res = client.post("/api/users", content=b'{"name": "x",', headers={"content-type": "application/json"})
    assert res.status_code == 422
    assert res.json()["detail"].startswith("body: not valid JSON at character")
    # a well-formed body with a bad field still names the field
    res = client.post("/api/users", json={"name": "zz", "role": "wizard", "password": "longenough1"})
    assert res.status_code == 422 and res.json()["detail"].startswith("role:")


def test_api_docs_page_sends_a_browser_to_login(app) -> None:  # type: ignore[no-untyped-def]
    client = client_for(app)
    res = client.get("/api/docs", headers={"accept": "text/html"}, follow_redirects=False)
    assert res.status_code == 303 and res.headers["location"] == "/login?next=/api/docs"
    assert client.get("/api/docs", headers={"accept": "application/json"}).status_code == 401  # scripts: JSON 401
    assert client.get("/api/openapi.json", headers={"accept": "text/html"}).status_code == 401  # the schema stays API
