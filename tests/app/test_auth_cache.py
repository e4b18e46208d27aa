"""The login cache (app.core.auth_cache): a verified token or session answers later requests without a query,
and every revocation, role change, deactivation or logout takes effect at the next request, also when another
process (another Database on the same data dir: a CLI, another server process) made it. The image route needs
no query either once it has seen the frame's episode."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

from sqlalchemy import event, update

from app.core import security
from app.core.auth_cache import EPOCH_FILE
from app.core.db import Database
from app.models import ApiToken
from app.services import users
from tests.support.app import client_for, make_user


@contextlib.contextmanager
def statements(db: Database) -> Iterator[list[str]]:
    """Every SQL statement the database runs inside the block."""
    seen: list[str] = []

    def record(_conn, _cursor, statement, *_args) -> None:  # type: ignore[no-untyped-def]
        seen.append(statement)

    event.listen(db.engine, "before_cursor_execute", record)
    try:
        yield seen
    finally:
        event.remove(db.engine, "before_cursor_execute", record)


def _token_id(db: Database, name: str) -> int:
    user_id = next(u.id for u in users.list_users(db) if u.name == name)
    return users.list_tokens(db, user_id)[0].id


def test_a_cached_token_needs_no_query_and_its_revocation_acts_at_once(app, db, toy_project) -> None:
    db.auth_cache.ttl_s = 3600  # a slow machine must not see an entry expire between two requests here
    c = client_for(app, make_user(db, "ann"))
    first = c.get("/api/projects/toy/next").json()
    assert c.get(first["image_url"]).status_code == 200
    neighbour = first["neighbours"][-1]["image_url"]
    with statements(db) as seen:
        me = c.get("/api/auth/me")
        image = c.get(neighbour)  # another frame of the episode: its reference came with the first miss
    assert me.status_code == 200 and image.status_code == 200 and image.content
    assert seen == [], seen
    users.revoke_token(db, _token_id(db, "ann"))
    assert c.get("/api/auth/me").status_code == 401
    assert c.get(neighbour).status_code == 401


def test_role_change_and_deactivation_act_at_the_next_request(app, db) -> None:
    make_user(db, "boss", "admin")  # the last admin cannot step down
    token = make_user(db, "rita")
    c = client_for(app, token)
    assert c.get("/api/users").status_code == 403
    rita = next(u for u in users.list_users(db) if u.name == "rita")
    users.update_user(db, rita.id, role="admin")
    assert c.get("/api/users").status_code == 200
    users.update_user(db, rita.id, role="annotator")
    assert c.get("/api/users").status_code == 403
    users.update_user(db, rita.id, is_active=False)
    assert c.get("/api/auth/me").status_code == 401


def test_a_change_made_by_another_process_is_seen_through_the_epoch_file(app, db, settings) -> None:
    token = make_user(db, "ann")
    c = client_for(app, token)
    assert c.get("/api/auth/me").status_code == 200
    # Another process on the same data dir (here: a second Database, as a CLI command or another server
    # process would hold): its in-process counter is not ours, only the file in the data dir carries the change.
    other = Database(settings.database_url, settings.data_dir / EPOCH_FILE)
    try:
        users.revoke_token(other, _token_id(other, "ann"))
    finally:
        other.dispose()
    assert (settings.data_dir / EPOCH_FILE).is_file()
    assert c.get("/api/auth/me").status_code == 401


def test_a_change_the_epoch_cannot_see_ends_within_the_ttl(app, db) -> None:
    token = make_user(db, "ann")
    c = client_for(app, token)
    assert c.get("/api/auth/me").status_code == 200
    db.auth_cache.ttl_s = 0.2
    # Written straight into the table (by hand, or by a tool that bypasses the services): no epoch change.
    with db.write() as s:
        s.execute(update(ApiToken).values(revoked_at=ApiToken.created_at))
    time.sleep(0.3)
    assert c.get("/api/auth/me").status_code == 401


def test_a_cached_session_still_needs_its_csrf_token_and_logout_ends_it(app, db) -> None:
    users.create_user(db, "ann", "annotator", "correct horse")
    db.auth_cache.ttl_s = 3600
    c = client_for(app)
    csrf = c.post("/api/auth/login", json={"username": "ann", "password": "correct horse"}).json()["csrf_token"]
    assert c.get("/api/auth/me").status_code == 200  # now cached
    with statements(db) as seen:
        assert c.get("/api/auth/me").json()["csrf_token"] == csrf
    assert seen == []
    assert c.post("/api/tokens", json={"name": "x"}).status_code == 403
    assert c.post("/api/tokens", json={"name": "x"}, headers={"X-CSRF-Token": "nope"}).status_code == 403
    raw = c.cookies.get(security.SESSION_COOKIE)
    assert c.post("/api/auth/logout", headers={"X-CSRF-Token": csrf}).status_code == 200
    again = client_for(app)
    again.cookies.set(security.SESSION_COOKIE, raw)
    assert again.get("/api/auth/me").status_code == 401


def test_a_refused_token_is_never_cached(app, db) -> None:
    c = client_for(app, "dsp_not-a-token")
    for _ in range(2):
        with statements(db) as seen:
            assert c.get("/api/auth/me").status_code == 401
        assert seen  # asked the database both times


def test_health_says_little_and_needs_no_login(app, db, settings) -> None:
    from app.jobs import service as job_service
    from app.models import JobWorker

    r = client_for(app).get("/api/health")
    assert r.status_code == 200
    body = r.json()
    assert set(body) == {"status", "database", "queue", "job_workers", "heartbeat_age_s"}
    assert body == {"status": "degraded", "database": "ok", "queue": "ok", "job_workers": 0, "heartbeat_age_s": None}
    job_service.register_worker(db, JobWorker(id="w1", host="somewhere", pid=1, queues=["cpu"], threads=1, gpus=0))
    app.state.health = None  # the answer is kept a second
    body = client_for(app).get("/api/health").json()
    assert body["status"] == "ok" and body["job_workers"] == 1 and 0 <= body["heartbeat_age_s"] < 60
    assert "somewhere" not in r.text and "w1" not in client_for(app).get("/api/health").text


def test_health_is_503_without_a_database(tmp_path) -> None:
    from app.main import create_app
    from tests.support.app import base_settings

    # A PostgreSQL database that does not exist: the server process is up, the database does not answer.
    settings = base_settings(tmp_path, "postgresql+psycopg://postgres@127.0.0.1:5432/dasip_missing_db_for_health")
    r = client_for(create_app(settings, run_migrations=False)).get("/api/health")
    assert r.status_code == 503 and r.json()["status"] == "down" and r.json()["database"] == "unreachable"
