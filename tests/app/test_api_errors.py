"""A malformed JSON body is a 422 that says so (not pydantic's bare "1: JSON decode error")."""

from __future__ import annotations

from tests.support.app import client_for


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


def _typed(schema: dict) -> bool:
    """A named model, a list of them, or a file (binary text); not a bare object or `{}`."""
    if "$ref" in schema:
        return True
    if schema.get("type") == "array":
        return _typed(schema.get("items") or {})
    return schema.get("type") == "string" and schema.get("format") == "binary"


def test_every_operation_declares_its_answer_and_its_errors(app) -> None:  # type: ignore[no-untyped-def]
    """Every operation of the schema documents a 2xx answer with a schema (a JSON model, or a file's media
    types) and the 4xx statuses it can answer, each with the one error body ErrorOut ({"detail": str}), plus
    5XX. FastAPI's validation array, which the API never sends, is declared nowhere."""
    schema = app.openapi()
    error_ref = "#/components/schemas/ErrorOut"
    assert schema["components"]["schemas"]["ErrorOut"]["properties"] == {
        "detail": {"type": "string", "title": "Detail", "description": "what went wrong, for a person to read"}}
    assert not {"HTTPValidationError", "ValidationError"} & set(schema["components"]["schemas"])
    operations = 0
    for path, ops in schema["paths"].items():
        for method, op in ops.items():
            where = (method, path)
            codes = op["responses"]
            ok = [c for c in codes if c.startswith("2") and c != "204"]
            assert ok, where
            for code in ok:
                content = codes[code].get("content") or {}
                assert content, (*where, code)
                for media, body in content.items():
                    assert _typed(body.get("schema") or {}), (*where, code, media, body)
            refused = [c for c in codes if c.startswith("4")]
            # each status named, no catch-all; the health probe takes no account and no parameter: it refuses nothing
            assert (refused or where == ("get", "/api/health")) and "4XX" not in codes, where
            for code in [*refused, "5XX"]:
                assert codes[code]["content"]["application/json"]["schema"]["$ref"] == error_ref, (*where, code)
            operations += 1
    assert operations > 60
