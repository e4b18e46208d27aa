"""Accounts: login and sessions, CSRF, password change, tokens, throttling, admin user management, the CLI."""

from __future__ import annotations

import dataclasses

from typer.testing import CliRunner

from app.core import security
from app.models import AuthSession, User
from app.services import users
from tests.support.app import client_for, make_user


def login(client, name: str, password: str):  # type: ignore[no-untyped-def]
    return client.post("/api/auth/login", json={"username": name, "password": password})


def test_login_session_cookie_csrf_logout(app, db) -> None:
    users.create_user(db, "ann", "annotator", "correct horse")
    c = client_for(app)
    assert c.get("/api/auth/me").status_code == 401
    assert login(c, "ann", "wrong password").status_code == 401
    r = login(c, "ann", "correct horse")
    assert r.status_code == 200
    csrf = r.json()["csrf_token"]
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "samesite=lax" in cookie.lower() and security.SESSION_COOKIE in cookie
    me = c.get("/api/auth/me").json()
    assert me["name"] == "ann" and me["via"] == "session" and me["csrf_token"] == csrf
    # The session is stored hashed: the cookie value itself is nowhere in the DB.
    raw = c.cookies.get(security.SESSION_COOKIE)
    with db.read() as s:
        stored = [a.token_hash for a in s.exec(__import__("sqlmodel").select(AuthSession)).all()]
    assert raw not in stored and security.token_hash(raw) in stored
    # State-changing requests with the cookie need the CSRF header.
    assert c.post("/api/tokens", json={"name": "x"}).status_code == 403
    assert c.post("/api/tokens", json={"name": "x"}, headers={"X-CSRF-Token": "nope"}).status_code == 403
    assert c.post("/api/tokens", json={"name": "x"}, headers={"X-CSRF-Token": csrf}).status_code == 201
    assert c.post("/api/auth/logout").status_code == 403
    assert c.post("/api/auth/logout", headers={"X-CSRF-Token": csrf}).status_code == 200
    # Logout revoked the session server-side: the old cookie no longer works.
    c2 = client_for(app)
    c2.cookies.set(security.SESSION_COOKIE, raw)
    assert c2.get("/api/auth/me").status_code == 401


def test_password_change_revokes_sessions(app, db) -> None:
    users.create_user(db, "ann", "annotator", "first password")
    a, b = client_for(app), client_for(app)
    csrf = login(a, "ann", "first password").json()["csrf_token"]
    login(b, "ann", "first password")
    r = a.post("/api/auth/password", json={"old_password": "nope nope", "new_password": "second password"},
               headers={"X-CSRF-Token": csrf})
    assert r.status_code == 422
    r = a.post("/api/auth/password", json={"old_password": "first password", "new_password": "second password"},
               headers={"X-CSRF-Token": csrf})
    assert r.status_code == 200
    assert a.get("/api/auth/me").status_code == 200  # the changing client got a fresh session
    assert b.get("/api/auth/me").status_code == 401  # every other session ended
    assert login(client_for(app), "ann", "first password").status_code == 401
    assert login(client_for(app), "ann", "second password").status_code == 200


def test_api_tokens_bearer_exempt_from_csrf_and_revocable(app, db) -> None:
    token = make_user(db, "script", "annotator")
    c = client_for(app, token)
    assert c.get("/api/auth/me").json()["via"] == "token"
    created = c.post("/api/tokens", json={"name": "second"})  # no CSRF header: Bearer requests are exempt
    assert created.status_code == 201
    second = created.json()
    assert second["token"].startswith(security.TOKEN_PREFIX)
    listed = c.get("/api/tokens").json()
    assert len(listed) == 2 and all("token" not in t for t in listed)  # the raw value is shown once only
    assert c.delete(f"/api/tokens/{second['id']}").status_code == 200
    assert client_for(app, second["token"]).get("/api/auth/me").status_code == 401
    assert client_for(app, "dsp_made-up").get("/api/auth/me").status_code == 401
    # Someone else's token is "unknown" to an annotator.
    other = make_user(db, "other", "annotator")
    other_id = client_for(app, other).get("/api/tokens").json()[0]["id"]
    assert c.delete(f"/api/tokens/{other_id}").status_code == 404


def test_login_throttled_after_ten_failures(app, db, settings) -> None:
    app.state.settings = dataclasses.replace(settings, login_failures_allowed=10)
    users.create_user(db, "ann", "annotator", "right password")
    c = client_for(app)
    for _ in range(10):
        assert login(c, "ann", "wrong").status_code == 401
    r = login(c, "ann", "right password")
    assert r.status_code == 429 and "Retry-After" in r.headers
    assert r.json()["detail"]
    # Another account from the same IP is not affected.
    users.create_user(db, "bob", "annotator", "bobs password")
    assert login(c, "bob", "bobs password").status_code == 200


def test_admin_manages_users(app, db) -> None:
    admin = client_for(app, make_user(db, "boss", "admin"))
    r = admin.post("/api/users", json={"name": "newbie", "role": "annotator", "password": "pw-123456"})
    assert r.status_code == 201 and r.json()["role"] == "annotator"
    assert admin.post("/api/users", json={"name": "newbie", "password": "pw-123456"}).status_code == 409
    assert admin.post("/api/users", json={"name": "x", "role": "god", "password": "pw-123456"}).status_code == 422
    assert admin.post("/api/users", json={"name": "short", "password": "pw"}).status_code == 422
    uid = r.json()["id"]
    c = client_for(app)
    login(c, "newbie", "pw-123456")
    assert c.get("/api/auth/me").status_code == 200
    assert admin.patch(f"/api/users/{uid}", json={"role": "researcher"}).json()["role"] == "researcher"
    assert admin.patch(f"/api/users/{uid}", json={"is_active": False}).status_code == 200
    assert c.get("/api/auth/me").status_code == 401  # deactivation ends the sessions
    names = [u["name"] for u in admin.get("/api/users").json()]
    assert names == ["boss", "newbie"]
    me = admin.get("/api/auth/me").json()
    assert admin.patch(f"/api/users/{me['id']}", json={"role": "annotator"}).status_code == 409  # last admin


def test_cli_user_add_list_token(settings, monkeypatch) -> None:
    from app.cli import commands_users  # noqa: F401  (registers the commands)
    from app.cli.groups import root

    monkeypatch.setenv("DASIP_DATA_DIR", str(settings.data_dir))
    monkeypatch.setenv("DASIP_DATABASE_URL", settings.database_url)
    from app.core.config import reset_settings_cache

    reset_settings_cache()
    try:
        runner = CliRunner()
        r = runner.invoke(root, ["user", "add", "carol", "--role", "researcher", "--password-stdin"],
                          input="carols password\n")
        assert r.exit_code == 0, r.output
        r = runner.invoke(root, ["user", "add", "dave"], input="")  # not a terminal: a password is generated
        assert r.exit_code == 0 and "password:" in r.output
        r = runner.invoke(root, ["user", "add", "eve", "--role", "wizard", "--password-stdin"], input="longenough\n")
        assert r.exit_code != 0
        r = runner.invoke(root, ["user", "list"])
        assert "carol" in r.output and "researcher" in r.output and "dave" in r.output
        r = runner.invoke(root, ["token", "create", "carol"])
        assert r.exit_code == 0
        raw = r.output.strip()
        from app.core.db import get_database

        assert users.user_for_token(get_database(settings), raw).name == "carol"
        with get_database(settings).read() as s:
            carol = users.get_user_by_name(s, "carol")
        assert isinstance(carol, User) and security.verify_password("carols password", carol.password_hash)
        r = runner.invoke(root, ["token", "create", "nobody"])
        assert r.exit_code != 0
    finally:
        reset_settings_cache()
