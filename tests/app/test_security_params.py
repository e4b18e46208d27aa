"""Query and path integers: bounded (422 outside, never a database overflow), ids written in plain digits;
a timeline segment with negative steps is refused."""

from __future__ import annotations

from urllib.parse import quote

from app.models import Job
from tests.support.app import client_for

MAX_ID = 2**31 - 1  # the largest id the API accepts: PostgreSQL's INTEGER
HTML = {"accept": "text/html"}


def _job(db) -> int:  # type: ignore[no-untyped-def]
    def tx(session) -> int:  # type: ignore[no-untyped-def]
        job = Job(kind="train-cnn", params={}, status="cancelled", message="made by the test")
        session.add(job)
        session.flush()
        return job.id

    return db.run_write(tx)


def test_integer_query_values_outside_their_bounds_are_422(app, db, tokens, toy_project) -> None:  # type: ignore[no-untyped-def]
    job = _job(db)
    c = client_for(app, tokens["researcher"])
    too_big = ["/api/jobs?before=99999999999999999999", f"/api/jobs/{job}?log_after=9223372036854775808",
               f"/api/jobs/{job}?log_after={MAX_ID + 1}", "/api/jobs?limit=501", f"/api/jobs/{job}?log_limit=0",
               "/api/rollouts?limit=99999999999999999999", "/api/projects/toy/review?limit=99999999999999999999",
               "/api/projects/toy/review?limit=0"]
    for path in too_big:
        r = c.get(path)
        assert r.status_code == 422, (path, r.status_code, r.text)
        assert isinstance(r.json()["detail"], str)
    assert c.get(f"/api/jobs?before={MAX_ID}").status_code == 200
    r = c.get(f"/api/jobs/{job}?log_after={MAX_ID}")
    assert r.status_code == 200 and r.json()["id"] == job


def test_every_integer_parameter_in_the_schema_has_bounds(app) -> None:  # type: ignore[no-untyped-def]
    checked = 0
    for path, ops in app.openapi()["paths"].items():
        for method, op in ops.items():
            for param in op.get("parameters", []):
                schemas = [param["schema"], *param["schema"].get("anyOf", [])]
                for schema in schemas:
                    if schema.get("type") == "integer":
                        where = (method, path, param["name"])
                        assert "minimum" in schema and "maximum" in schema, where
                        assert schema["maximum"] <= 2**63 - 1, where
                        checked += 1
    assert checked >= 25


def test_ids_are_plain_digits(app, db, tokens, toy_project) -> None:  # type: ignore[no-untyped-def]
    job = _job(db)
    c = client_for(app, tokens["researcher"])
    assert c.get("/api/frames/1").status_code == 200
    for bad in ("1.0", "+1", " 1", "1 ", "1e0", "0x1", "\uff11", "\u00b9", "01.", "1_0"):
        r = c.get(f"/api/frames/{quote(bad)}")
        assert r.status_code == 404, (bad, r.status_code)
        r = c.get(f"/api/jobs?before={quote(bad)}")
        assert r.status_code == 422 and r.json()["detail"].startswith("before:"), (bad, r.text)
        # Pages that take an id in the path or the query answer their 404 page (or ignore a bad ?episode=).
        for page in (f"/jobs/{quote(bad)}", f"/rollouts/{quote(bad)}"):
            assert c.get(page, headers=HTML).status_code == 404, (page, bad)
        assert c.get(f"/projects/toy/timeline?episode={quote(bad)}", headers=HTML).status_code == 200
    assert c.get(f"/jobs/{job}", headers=HTML).status_code == 200
    assert c.get("/projects/toy/timeline?episode=99999999999999999999", headers=HTML).status_code == 200


def test_a_timeline_with_negative_steps_is_refused(app, tokens, toy_project) -> None:  # type: ignore[no-untyped-def]
    c = client_for(app, tokens["a1"])
    for segment in ({"start": -10, "end": -1, "label": "I"}, {"start": -1, "end": 5, "label": "I"}):
        r = c.put("/api/episodes/1/timeline", json={"segments": [segment]})
        assert r.status_code == 422 and "start" in r.json()["detail"], r.text
    r = c.put("/api/episodes/1/timeline", json={"segments": [{"start": 0, "end": 9, "label": "I"}]})
    assert r.status_code == 200 and r.json()["voted"] > 0
