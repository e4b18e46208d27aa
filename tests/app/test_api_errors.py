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


def test_the_schema_declares_the_error_body_everywhere(app) -> None:  # type: ignore[no-untyped-def]
    """Every operation documents its 4xx and 5xx answers as ErrorOut ({"detail": str}); FastAPI's validation
    array, which the API never sends, is declared nowhere."""
    schema = app.openapi()
    assert schema["components"]["schemas"]["ErrorOut"]["properties"] == {
        "detail": {"type": "string", "title": "Detail", "description": "what went wrong, for a person to read"}}
    assert not {"HTTPValidationError", "ValidationError"} & set(schema["components"]["schemas"])
    operations = 0
    for path, ops in schema["paths"].items():
        for method, op in ops.items():
            codes = op["responses"]
            assert "422" not in codes, (method, path)
            for code in ("4XX", "5XX"):
                ref = codes[code]["content"]["application/json"]["schema"]["$ref"]
                assert ref == "#/components/schemas/ErrorOut", (method, path, code)
            operations += 1
    assert operations > 40
