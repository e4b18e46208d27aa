"""Login: throttling counts attempts atomically and believes X-Forwarded-For only from a configured proxy; a
cross-site login is refused; a password change revokes API tokens only when asked, deactivation always."""

from __future__ import annotations

import dataclasses
import os
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from app.core import security
from app.services import users
from app.services.errors import NotAuthenticated, Throttled
from tests.support.app import client_for, make_user

ROOT = Path(__file__).resolve().parents[2]


def _login(client, name: str, password: str, **headers: str):  # type: ignore[no-untyped-def]
    return client.post("/api/auth/login", json={"username": name, "password": password}, headers=headers)


def test_parallel_bad_logins_check_only_the_allowed_number_of_passwords(db) -> None:  # type: ignore[no-untyped-def]
    users.create_user(db, "ann", "annotator", "right password")

    def attempt(_: int) -> str:
        try:
            users.login(db, "ann", "wrong password", ip="198.51.100.7", failures_allowed=10)
        except NotAuthenticated:
            return "checked"  # the password was checked (and was wrong)
        except Throttled:
            return "throttled"
        return "logged in"

    with ThreadPoolExecutor(30) as pool:
        outcomes = list(pool.map(attempt, range(30)))
    assert outcomes.count("checked") == 10 and outcomes.count("throttled") == 20, outcomes
    with pytest.raises(Throttled):
        users.login(db, "ann", "right password", ip="198.51.100.7", failures_allowed=10)
    # Another address of the same account still gets its own ten tries, and a success clears its count.
    users.login(db, "ann", "right password", ip="198.51.100.8", failures_allowed=10)


def test_forwarded_for_counts_only_behind_a_configured_proxy(app, db, settings) -> None:  # type: ignore[no-untyped-def]
    users.create_user(db, "ann", "annotator", "right password")
    app.state.settings = dataclasses.replace(settings, login_failures_allowed=3)
    # The connection comes from loopback, as it does behind a proxy on the same machine.
    c = TestClient(app, client=("127.0.0.1", 50000), raise_server_exceptions=False)
    for n in range(3):
        assert _login(c, "ann", "wrong", **{"X-Forwarded-For": f"203.0.113.{n}"}).status_code == 401
    assert _login(c, "ann", "right password", **{"X-Forwarded-For": "203.0.113.99"}).status_code == 429

    from app.main import create_app

    behind = create_app(dataclasses.replace(settings, login_failures_allowed=3, trusted_proxies=("127.0.0.0/8",)),
                        run_migrations=False)
    c = TestClient(behind, client=("127.0.0.1", 50000), raise_server_exceptions=False)
    for _ in range(3):
        assert _login(c, "ann", "wrong", **{"X-Forwarded-For": "203.0.113.1"}).status_code == 401
    assert _login(c, "ann", "right password", **{"X-Forwarded-For": "203.0.113.1"}).status_code == 429
    assert _login(c, "ann", "right password", **{"X-Forwarded-For": "203.0.113.2"}).status_code == 200
    # A client that is not the proxy cannot pick its address either.
    other = TestClient(behind, client=("192.0.2.5", 50000), raise_server_exceptions=False)
    for n in range(3):
        assert _login(other, "ann", "wrong", **{"X-Forwarded-For": f"203.0.113.{50 + n}"}).status_code == 401
    assert _login(other, "ann", "right password", **{"X-Forwarded-For": "203.0.113.60"}).status_code == 429


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dasip_serve_ignores_forwarded_for_by_default(tmp_path: Path) -> None:
    """The real server: uvicorn's own default would believe X-Forwarded-For from 127.0.0.1."""
    port = _free_port()
    data = tmp_path / "data"
    env = {**os.environ, "DASIP_DATA_DIR": str(data), "DASIP_DEMO": "0", "DASIP_ADMIN_PASSWORD": "admin password 1",
           "DASIP_DATABASE_URL": f"sqlite:///{data / 'dasip.db'}", "DASIP_QUEUE_URL": f"sqlite:///{data / 'queue.db'}",
           "DASIP_PORT": str(port), "DASIP_TRUSTED_PROXIES": "", "FORWARDED_ALLOW_IPS": "127.0.0.1"}
    log = tmp_path / "serve.log"
    with log.open("wb") as out:
        proc = subprocess.Popen([sys.executable, "-c", "from app.cli import main; main()", "serve", "--no-worker"],
                                cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            if proc.poll() is not None:
                pytest.fail(f"dasip serve exited with {proc.returncode}: {log.read_text()[-2000:]}")
            try:
                httpx.get(base + "/login", timeout=2)
                break
            except httpx.HTTPError:
                if time.monotonic() > deadline:
                    pytest.fail(f"dasip serve did not answer: {log.read_text()[-2000:]}")
                time.sleep(0.2)
        with httpx.Client(base_url=base, timeout=30) as c:
            for n in range(10):
                r = _login(c, "admin", "wrong", **{"X-Forwarded-For": f"203.0.113.{n}"})
                assert r.status_code == 401, r.text
            r = _login(c, "admin", "admin password 1", **{"X-Forwarded-For": "203.0.113.200"})
            assert r.status_code == 429, r.text
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_a_cross_site_login_is_refused(app, db, settings) -> None:  # type: ignore[no-untyped-def]
    users.create_user(db, "ann", "annotator", "right password")
    form = {"username": "ann", "password": "right password"}
    for headers in ({"Origin": "https://evil.example"}, {"Origin": "null"},
                    {"Referer": "https://evil.example/page.html"}, {"Origin": "http://testserver.evil.example"}):
        c = client_for(app)
        r = c.post("/api/auth/login", data=form, headers=headers)
        assert r.status_code == 403 and "cross-site" in r.json()["detail"], (headers, r.text)
        assert security.SESSION_COOKIE not in r.headers.get("set-cookie", "")
        assert c.get("/api/auth/me").status_code == 401
    # The studio's own pages (Origin = this host), and scripts (no Origin, no Referer), log in.
    for headers in ({"Origin": "http://testserver"}, {"Referer": "http://testserver/login?next=/projects"}, {}):
        c = client_for(app)
        r = c.post("/api/auth/login", data=form, headers=headers)
        assert r.status_code == 200, (headers, r.text)
        assert c.get("/api/auth/me").json()["name"] == "ann"
    # Behind a proxy that rewrites Host, DASIP_ORIGINS names the public origin.
    app.state.settings = dataclasses.replace(settings, origins=("https://studio.example",))
    assert client_for(app).post("/api/auth/login", data=form, headers={"Origin": "https://studio.example"}).status_code == 200


def test_a_password_change_revokes_tokens_only_when_asked(app, db) -> None:  # type: ignore[no-untyped-def]
    users.create_user(db, "ann", "annotator", "first password")
    token = users.create_token(db, users.login(db, "ann", "first password", ip="x")[1].id, "script")[0]
    c = client_for(app)
    csrf = _login(c, "ann", "first password").json()["csrf_token"]
    r = c.post("/api/auth/password", json={"old_password": "first password", "new_password": "second password"},
               headers={"X-CSRF-Token": csrf})
    assert r.status_code == 200 and r.json()["tokens_revoked"] == 0 and r.json()["tokens_active"] == 1
    assert client_for(app, token).get("/api/auth/me").status_code == 200  # kept: the answer says so
    csrf = r.json()["csrf_token"]
    r = c.post("/api/auth/password", json={"old_password": "second password", "new_password": "third password",
                                            "revoke_tokens": True}, headers={"X-CSRF-Token": csrf})
    assert r.status_code == 200 and r.json()["tokens_revoked"] == 1 and r.json()["tokens_active"] == 0
    assert client_for(app, token).get("/api/auth/me").status_code == 401
    assert c.get("/api/auth/me").status_code == 200  # this session goes on


def test_admin_password_reset_and_deactivation_and_tokens(app, db) -> None:  # type: ignore[no-untyped-def]
    admin = client_for(app, make_user(db, "boss", "admin"))
    token = make_user(db, "bob", "annotator")
    uid = client_for(app, token).get("/api/auth/me").json()["id"]
    assert admin.patch(f"/api/users/{uid}", json={"password": "new password 1"}).status_code == 200
    assert client_for(app, token).get("/api/auth/me").status_code == 200
    second = users.create_token(db, uid, "two")[0]
    assert admin.patch(f"/api/users/{uid}", json={"password": "new password 2", "revoke_tokens": True}).status_code == 200
    assert client_for(app, token).get("/api/auth/me").status_code == 401
    assert client_for(app, second).get("/api/auth/me").status_code == 401
    # Deactivation revokes the tokens: they stay dead when the account comes back.
    third = users.create_token(db, uid, "three")[0]
    assert admin.patch(f"/api/users/{uid}", json={"is_active": False}).status_code == 200
    assert admin.patch(f"/api/users/{uid}", json={"is_active": True}).status_code == 200
    assert client_for(app, third).get("/api/auth/me").status_code == 401
    assert all(t["revoked"] for t in admin.get("/api/tokens").json() if t["user_id"] == uid)


def test_cli_passwd_says_what_happens_to_tokens(settings, db, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from app.cli import commands_users  # noqa: F401  (registers the commands)
    from app.cli.groups import root
    from app.core.config import reset_settings_cache

    token = make_user(db, "carol", "researcher")
    monkeypatch.setenv("DASIP_DATA_DIR", str(settings.data_dir))
    monkeypatch.setenv("DASIP_DATABASE_URL", settings.database_url)
    reset_settings_cache()
    try:
        runner = CliRunner()
        r = runner.invoke(root, ["user", "passwd", "carol", "--password-stdin"], input="carols password 1\n")
        assert r.exit_code == 0 and "1 API token(s) still work: add --revoke-tokens" in r.output, r.output
        assert users.user_for_token(db, token) is not None
        r = runner.invoke(root, ["user", "passwd", "carol", "--password-stdin", "--revoke-tokens"],
                          input="carols password 2\n")
        assert r.exit_code == 0 and "1 API token(s) revoked" in r.output, r.output
        assert users.user_for_token(db, token) is None
    finally:
        reset_settings_cache()
