"""A bounded property-based run over the OpenAPI schema (schemathesis): no request may answer 5xx, and every
answer is the one the schema declares.

Every operation of `/api/openapi.json` gets schemathesis's coverage phase (each parameter's boundaries and
wrong types: the largest id, an integer just past it, "0.5", a missing field ...) and `MAX_EXAMPLES` generated
valid requests. Path ids are often drawn from the seeded ids (1, 2, 3), so requests reach the database, and
query integers from edge values (2**31, the 64-bit limits, 10**20). The run is seeded, so it is repeatable, and
bounded by the number of examples: one pass (schemathesis repeats its fuzzing phase only when given a time
budget, so none is given; pytest's timeout is the safety net).

The data dir is the test's own throwaway one, seeded with the toy project (ids 1.. exist) and a finished job. The
fuzzer creates, changes and revokes real objects, its own admin token and account included, so every request
goes through `FreshAdmin`, which puts a live admin token on it (a new admin when the last one was revoked,
deactivated or demoted).

Every 4xx answer must also be the declared `ErrorOut` body, `{"detail": "<message>"}` and nothing else, and
schemathesis's response checks hold for every answer (`RESPONSE_CHECKS`): its status is one the operation
documents, its content type too, its body validates against the status's schema (the response models of
app/schemas, which forbid undeclared keys) and its declared headers are there.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import pytest
from starlette.concurrency import run_in_threadpool

from app.core.db import Database
from app.models import Job
from app.services import users as user_service
from tests.support.app import make_user

MAX_EXAMPLES = 10  # generated cases per operation in the fuzzing phase
REQUEST_TIMEOUT_S = 120  # a request slower than this is a hang, not a loaded machine
RESPONSE_CHECKS = ("status_code_conformance", "content_type_conformance", "response_schema_conformance",
                   "response_headers_conformance")
EDGE_INTEGERS = [0, 1, 2, 2**31 - 1, 2**31, 2**53 + 1, 2**63 - 1, 2**63, 2**64, 10**20, -(2**63) - 1]


class FreshAdmin:
    """ASGI wrapper: replaces the request's credentials with a live admin token (made anew when needed)."""

    def __init__(self, app: Any, db: Database) -> None:
        self.app = app
        self.db = db
        self.token = make_user(db, "fuzz-admin", "admin")
        self.made = 1

    def _live(self) -> str:
        user = user_service.user_for_token(self.db, self.token)
        if user is None or user.role != "admin":
            self.made += 1
            self.token = make_user(self.db, f"fuzz-admin-{self.made}", "admin")
        return self.token

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] == "http":
            token = await run_in_threadpool(self._live)
            headers = [(k, v) for k, v in scope["headers"] if k.lower() not in (b"authorization", b"cookie")]
            scope = {**scope, "headers": [*headers, (b"authorization", f"Bearer {token}".encode())]}
        await self.app(scope, receive, send)


def _job(db: Database) -> None:
    def tx(session) -> None:  # type: ignore[no-untyped-def]
        session.add(Job(kind="train-cnn", params={}, status="cancelled", message="seeded for the fuzz run"))

    db.run_write(tx)


def _integer_parameters(asgi: Any, token: str) -> dict[str, str]:
    """`location.name` of every integer path and query parameter in the schema -> the dictionary to draw from."""
    from starlette.testclient import TestClient

    schema = TestClient(asgi).get("/api/openapi.json", headers={"Authorization": f"Bearer {token}"}).json()
    out = {}
    for ops in schema["paths"].values():
        for op in ops.values():
            for param in op.get("parameters", []):
                types = [param["schema"].get("type"), *(s.get("type") for s in param["schema"].get("anyOf", []))]
                if "integer" in types and param["in"] in ("path", "query"):
                    out[f"{param['in']}.{param['name']}"] = "ids" if param["in"] == "path" else "edges"
    return out


def _config(seed: int, integers: dict[str, str], *, fuzzing: bool) -> Any:
    from schemathesis.config import SchemathesisConfig

    probability = {"ids": 0.6, "edges": 0.5}
    return SchemathesisConfig.from_dict({
        "seed": seed,
        "workers": 1,
        # schemathesis fails a request after 10 s by default; in-process on a loaded 2-core machine a cold
        # import can take that long. A hang still fails: pytest's timeout stops the run.
        "request-timeout": REQUEST_TIMEOUT_S,
        # Path ids mostly name the seeded objects (so requests reach the database), query integers are often
        # the edges; the fuzzer's own draws fill the rest.
        "dictionaries": {"ids": {"values": [1, 2, 3]}, "edges": {"values": EDGE_INTEGERS}},
        "parameters": {key: {"dictionary": name, "probability": probability[name]} for key, name in integers.items()},
        "generation": {"max-examples": MAX_EXAMPLES},
        "checks": {"enabled": False, "not_a_server_error": {"enabled": True},
                   **{name: {"enabled": True} for name in RESPONSE_CHECKS}},
        "phases": {
            "examples": {"enabled": False},
            "coverage": {"enabled": True, "unexpected-methods": []},
            # Valid requests only: the coverage phase sends the wrong types and out-of-range values.
            "fuzzing": {"enabled": fuzzing, "generation": {"mode": "positive"}},
            "stateful": {"enabled": False},
        },
    })


def _error_body_problem(content: bytes) -> str | None:
    """None when an error answer is exactly the declared ErrorOut ({"detail": str}), else what is wrong."""
    try:
        body = json.loads(content)
    except ValueError:
        return f"not JSON: {content[:80]!r}"
    if not isinstance(body, dict) or set(body) != {"detail"} or not isinstance(body["detail"], str):
        return f"not {{'detail': str}}: {str(body)[:80]}"
    return None


@dataclasses.dataclass
class Outcome:
    cases: int = 0
    server_errors: list[str] = dataclasses.field(default_factory=list)  # 5xx answers and unhandled exceptions
    bad_error_bodies: list[str] = dataclasses.field(default_factory=list)
    contract: list[str] = dataclasses.field(default_factory=list)  # failed response checks
    stop: Any = None


def _run(asgi: Any, token: str, seed: int, *, fuzzing: bool) -> Outcome:
    import schemathesis
    from schemathesis.engine import events, from_schema

    config = _config(seed, _integer_parameters(asgi, token), fuzzing=fuzzing)
    schema = schemathesis.openapi.from_asgi("/api/openapi.json", asgi, config=config,
                                            headers={"Authorization": f"Bearer {token}"})
    out = Outcome()
    for event in from_schema(schema).execute():
        if isinstance(event, events.ScenarioFinished):
            out.cases += len(event.recorder.cases)
            for case_id, interaction in event.recorder.interactions.items():
                response = interaction.response
                if response is None or response.status_code < 400:
                    continue
                case = event.recorder.cases[case_id].value
                what = f"{response.status_code} {case.method} {case.formatted_path} query={case.query}"
                if response.status_code >= 500:
                    out.server_errors.append(f"{what} body={str(case.body)[:200]}")
                elif (problem := _error_body_problem(response.content)) is not None:
                    out.bad_error_bodies.append(f"{what}: {problem}")
            out.contract += _failed_checks(event.recorder)
        elif isinstance(event, events.NonFatalError | events.FatalError):
            # The test client re-raises an exception the app let through (its answer was a 500).
            out.server_errors.append(str(getattr(event, "info", event))[:600])
        elif isinstance(event, events.EngineFinished):
            out.stop = event.stop_reason
    return out


def _failed_checks(recorder: Any) -> list[str]:
    """`check: status method path: what` for every response check that failed in a scenario."""
    from schemathesis.engine import Status

    out = []
    for case_id, nodes in recorder.checks.items():
        case = recorder.cases[case_id].value
        interaction = recorder.interactions.get(case_id)
        status = interaction.response.status_code if interaction and interaction.response else "-"
        for node in nodes:
            if node.name in RESPONSE_CHECKS and node.status == Status.FAILURE:
                failure = node.failure_info.failure if node.failure_info else None
                why = f"{getattr(failure, 'title', '')}: {getattr(failure, 'message', '')}" if failure else ""
                out.append(f"{node.name} {status} {case.method} {case.path}: {why}"[:400])
    return out


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_no_operation_answers_a_server_error(app, db, backend, toy_project) -> None:  # type: ignore[no-untyped-def]
    """SQLite: coverage and fuzzing phases. PostgreSQL (the stricter database: 32-bit ids, enforced VARCHAR
    lengths): the coverage phase, whose boundary values are where the two databases differ."""
    from schemathesis.engine import StopReason

    _job(db)
    wrapped = FreshAdmin(app, db)
    out = _run(wrapped, wrapped.token, seed=20261201, fuzzing=backend == "sqlite")
    assert not out.server_errors, "\n".join(sorted(set(out.server_errors))[:30])
    assert not out.bad_error_bodies, "\n".join(sorted(set(out.bad_error_bodies))[:30])
    assert not out.contract, "\n".join(sorted(set(out.contract))[:30])
    assert out.stop == StopReason.COMPLETED, out.stop
    assert out.cases > 500  # every operation was exercised, not just a few
