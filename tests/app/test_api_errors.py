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
