"""Security: nothing without login, role checks, CSRF, ids never become paths, bad uploads leave nothing behind."""

from __future__ import annotations

import dataclasses
import io
import re

from fastapi.routing import APIRoute
from starlette.routing import Route

from app.services import users
from tests.support.app import client_for, make_user
from tests.support.uploads import stored_state, zip_folder, zip_members

# The login, and the health probe (app/api/routes/health.py: booleans and a worker count, nothing about the data).
PUBLIC = {("POST", "/api/auth/login"), ("GET", "/login"), ("GET", "/api/health")}
PARAM_VALUES = {"project": "toy", "frame_id": "1", "episode_id": "1", "user_id": "1", "token_id": "1",
                "snapshot_id": "snap-0000000000000000"}


def _routes(app) -> list[tuple[str, str]]:  # type: ignore[no-untyped-def]
    """(method, path) of every route, including those of included routers (none adds a prefix of its own)."""
    out = []

    def walk(routes) -> None:  # type: ignore[no-untyped-def]
        for route in routes:
            inner = getattr(route, "original_router", None)
            if inner is not None:
                walk(inner.routes)
            elif isinstance(route, APIRoute | Route):
                out.extend((m, route.path) for m in sorted(route.methods or []) if m != "HEAD")

    walk(app.routes)
    return sorted(set(out))


def _fill(path: str, value: str | None = None) -> str:
    return re.sub(r"\{(\w+)(:[^}]*)?\}", lambda m: value if value is not None else PARAM_VALUES.get(m.group(1), "1"), path)


def test_no_route_answers_without_login(app, toy_project) -> None:
    anonymous = client_for(app)
    checked = 0
    for method, path in _routes(app):
        if (method, path) in PUBLIC:
            continue
        r = anonymous.request(method, _fill(path), follow_redirects=False, headers={"accept": "text/html"})
        if path.startswith("/api/") and path != "/api/docs":  # /api/docs is a page: browsers go to the login
            assert r.status_code == 401, (method, path, r.status_code)
            assert r.json() == {"detail": r.json()["detail"]} and isinstance(r.json()["detail"], str)
        else:
            assert r.status_code in (401, 302, 303, 307), (method, path, r.status_code)
            if r.status_code != 401:
                assert r.headers["location"].startswith("/login")
        checked += 1
    assert checked > 30
    # Images by id only, and only with a login; the data dir is never served.
    assert anonymous.get("/api/frames/1/image").status_code == 401
    for probe in ("/frames/", "/static/../dasip.db", "/dasip.db", "/api/frames/1/../../dasip.db"):
        assert anonymous.get(probe).status_code in (401, 404)


ANNOTATOR_FORBIDDEN = [
    ("GET", "/api/users"), ("POST", "/api/users"), ("PATCH", "/api/users/1"),
    ("POST", "/api/projects"), ("PATCH", "/api/projects/toy"),
    ("GET", "/api/projects/toy/agreement"), ("GET", "/api/projects/toy/export"),
    ("GET", "/api/projects/toy/review"), ("PUT", "/api/frames/1/adjudication"),
    ("DELETE", "/api/frames/1/adjudication"), ("POST", "/api/projects/toy/snapshots"),
    ("GET", "/api/projects/toy/snapshots"), ("GET", "/api/projects/toy/snapshots/snap-0000000000000000"),
    ("GET", "/api/projects/toy/imports"), ("POST", "/api/projects/toy/imports"),
]
RESEARCHER_FORBIDDEN = [
    ("GET", "/api/users"), ("POST", "/api/users"), ("PATCH", "/api/users/1"),
    ("POST", "/api/projects"), ("PATCH", "/api/projects/toy"),
]


def test_each_role_is_refused_what_it_may_not_do(app, toy_project, tokens) -> None:
    body = {"name": "x", "password": "long enough", "label": "I", "k": 3}
    for role, forbidden in (("a1", ANNOTATOR_FORBIDDEN), ("researcher", RESEARCHER_FORBIDDEN)):
        c = client_for(app, tokens[role])
        for method, path in forbidden:
            r = c.request(method, path, json=body)
            assert r.status_code == 403, (role, method, path, r.status_code, r.text)
            assert "role" in r.json()["detail"]
    res = client_for(app, tokens["researcher"])
    assert res.get("/api/projects/toy/agreement").status_code == 200
    assert res.get("/api/projects/toy/review").status_code == 200
    assert client_for(app, tokens["admin"]).get("/api/users").status_code == 200


def test_csrf_required_for_every_cookie_write(app, db, toy_project) -> None:
    users.create_user(db, "ann", "admin", "password 1")
    c = client_for(app)
    csrf = c.post("/api/auth/login", json={"username": "ann", "password": "password 1"}).json()["csrf_token"]
    writes = [(m, p) for m, p in _routes(app) if m in ("POST", "PUT", "PATCH", "DELETE") and p.startswith("/api/")
              and (m, p) not in PUBLIC]
    assert len(writes) >= 12
    for method, path in writes:
        r = c.request(method, _fill(path), json={"label": "I"})
        assert r.status_code == 403, (method, path, r.status_code)
        assert "CSRF" in r.json()["detail"]
    # With the header the same session works.
    assert c.put("/api/frames/1/vote", json={"label": "I"}, headers={"X-CSRF-Token": csrf}).status_code == 200


EVIL_IDS = ["..%2F..%2Fetc%2Fpasswd", "%2e%2e%2f%2e%2e%2fdasip.db", "..", "1%00", "-1", "0", "99999999999999999999",
            "1;DROP TABLE frame", "%2Fetc%2Fpasswd", "snap-..%2F..%2Fx", "TOY"]


def test_path_traversal_in_any_id_is_404(app, toy_project, tokens) -> None:
    c = client_for(app, tokens["admin"])
    routes = [(m, p) for m, p in _routes(app) if p.startswith("/api/") and "{" in p]
    assert len(routes) >= 20
    for evil in EVIL_IDS:
        for method, path in routes:
            r = c.request(method, _fill(path, evil), json={"label": "I"})
            assert r.status_code in (404, 405), (method, path, evil, r.status_code, r.text)


def _upload(c, name: str, data: bytes, project: str = "toy"):  # type: ignore[no-untyped-def]
    return c.post(f"/api/projects/{project}/imports", files={"file": (name, io.BytesIO(data))}, data={"every": "5"})


def test_bad_uploads_are_refused_and_leave_nothing(app, db, settings, tokens, toy_store) -> None:
    from app.services.projects import create_project

    create_project(db, "toy")
    app.state.settings = dataclasses.replace(settings, upload_max_bytes=200_000)
    c = client_for(app, tokens["researcher"])
    before = stored_state(db, settings)
    bad = [
        ("notes.txt", b"hello", 415),
        ("empty.zip", b"", 400),
        ("broken.zip", b"PK\x03\x04 not really a zip", 400),
        ("evil.zip", zip_members({"../../outside.txt": b"x"}), 400),
        ("abs.zip", zip_members({"/etc/cron.d/x": b"x"}), 400),
        ("nothing.zip", zip_members({"readme.md": b"no data here"}), 422),
        ("fake.hdf5", b"\x89HDF\r\n\x1a\n but truncated", 422),
        ("fake.mp4", b"\x00\x00\x00\x18ftypmp42 garbage", 422),
        ("big.zip", b"0" * 300_000, 413),
        ("bomb.zip", zip_members({"a.bin": b"\0" * 400_000}), 413),
    ]
    for name, data, status in bad:
        r = _upload(c, name, data)
        assert r.status_code == status, (name, r.status_code, r.text)
        detail = r.json()["detail"]
        assert isinstance(detail, str) and str(settings.data_dir) not in detail  # no server paths leak
        assert stored_state(db, settings) == before, name
    assert not (settings.data_dir / "outside.txt").exists()
    # Unknown project: 404, and nothing stored either.
    assert _upload(c, "ok.zip", zip_folder(toy_store), project="nope").status_code == 404
    assert stored_state(db, settings) == before
    # A good upload after all that.
    r = _upload(c, "toy.zip", zip_folder(toy_store))
    assert r.status_code == 201, r.text
    assert r.json()["episodes"] == 2 and r.json()["frames"] > 0
    rows, files = stored_state(db, settings)
    assert rows[0] == 1 and files[0] == [] and files[1] and files[2]  # the upload itself is gone
    assert client_for(app, tokens["researcher"]).get("/api/projects/toy/imports").json()[0]["name"] == "toy"


def test_errors_are_json_with_a_message(app, tokens) -> None:
    c = client_for(app, make_user(app.state.db, "x"))
    for path in ("/api/nothing-here", "/api/frames/abc", "/api/projects/zzz"):
        r = c.get(path)
        assert r.status_code == 404 and set(r.json()) == {"detail"}
    r = c.put("/api/frames/1/vote", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code in (404, 422) and isinstance(r.json()["detail"], str)


def test_unmatched_page_paths_get_the_html_404_page_and_the_api_keeps_json(app, tokens) -> None:
    html = {"Accept": "text/html,application/xhtml+xml,*/*;q=0.8"}
    c = client_for(app, tokens["a1"])
    for path in ("/nope", "/projects/a/b/c"):
        r = c.get(path, headers=html)
        assert r.status_code == 404 and r.headers["content-type"].startswith("text/html"), path
        assert 'data-testid="error-page"' in r.text and path in r.text
        assert '<span class="user-name">a1</span>' in r.text  # the layout shows who is logged in
    anonymous = client_for(app)
    r = anonymous.get("/nope", headers=html)
    assert r.status_code == 404 and 'data-testid="error-page"' in r.text
    # API paths, other methods and non-browser clients keep the JSON answer.
    for client, method, path, headers in ((c, "GET", "/api/nope", html), (c, "GET", "/nope", {}),
                                          (c, "POST", "/nope", html), (anonymous, "GET", "/api/frames/x/y", html)):
        r = client.request(method, path, headers=headers)
        assert r.status_code in (404, 405) and r.json()["detail"], (method, path)
