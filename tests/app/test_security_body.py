"""Request bodies: an upload's sender is checked before the body is read, and every body has a limit.

The server-side byte count comes from `Counting`, an ASGI wrapper around the whole app that adds up what the
app's `receive()` handed over. Two tests run a real uvicorn on a free port (in a thread), because only a real
server streams a body in chunks.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import socket
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import uvicorn

from app.core import security
from app.services import users
from tests.support.app import client_for

MB = 1024 * 1024
SLACK = MB // 2  # uvicorn hands a body over in pieces of up to a few hundred KB: a cut-off overshoots by one


class Counting:
    """Counts the request-body bytes the wrapped app received."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self.read = 0

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        async def counted() -> dict:
            message = await receive()
            if message["type"] == "http.request":
                self.read += len(message.get("body", b""))
            return message

        await self.app(scope, counted, send)


@contextlib.contextmanager
def live(app: Any) -> Iterator[int]:
    """uvicorn serving `app` on 127.0.0.1 (a free port) in a thread; yields the port."""
    config = uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", lifespan="off", proxy_headers=False)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            pytest.fail("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield server.servers[0].sockets[0].getsockname()[1]
    finally:
        server.should_exit = True
        thread.join(10)


def _multipart_head(boundary: str) -> bytes:
    return (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"big.zip\"\r\n"
            "Content-Type: application/zip\r\n\r\n").encode()


def _send_and_read(port: int, head: bytes, chunks: Iterator[bytes]) -> tuple[int, bytes]:
    """Send `head`, then the chunks from a second thread while this one reads the answer: (status, body)."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=60)

    def pump() -> None:
        with contextlib.suppress(OSError):  # the server answers and closes early: that is the point
            sock.sendall(head)
            for chunk in chunks:
                sock.sendall(chunk)

    sender = threading.Thread(target=pump, daemon=True)
    sender.start()
    data = b""
    with contextlib.suppress(OSError):
        while b"\r\n\r\n" not in data or len(data) < data.index(b"\r\n\r\n") + 4 + _length(data):
            part = sock.recv(65536)
            if not part:
                break
            data += part
    sock.close()
    sender.join(30)
    status = int(data.split(b" ", 2)[1]) if data.startswith(b"HTTP/1.1 ") else 0
    return status, data.partition(b"\r\n\r\n")[2]


def _length(data: bytes) -> int:
    for line in data.partition(b"\r\n\r\n")[0].split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            return int(value.strip())
    return 0


def _files(folder: Path) -> list[str]:
    return sorted(str(p) for p in folder.rglob("*") if p.is_file()) if folder.exists() else []


@pytest.fixture
def spool_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The folder Python's tempfile (and so Starlette's spooled uploads) writes to during the test."""
    folder = tmp_path / "spool"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    return folder


def test_upload_routes_are_every_multipart_route(app) -> None:  # type: ignore[no-untyped-def]
    from app.api.limits import upload_role

    multipart = []
    for path, ops in app.openapi()["paths"].items():
        for method, op in ops.items():
            if "multipart/form-data" in op.get("requestBody", {}).get("content", {}):
                multipart.append((method.upper(), path.replace("{project}", "toy")))
    assert multipart == [("POST", "/api/projects/toy/imports")]
    for method, path in multipart:
        assert upload_role(method, path) is not None, (method, path)


def test_an_anonymous_50_mb_upload_is_refused_before_it_is_read(app, db, settings, tokens, spool_dir) -> None:  # type: ignore[no-untyped-def]
    from app.services.projects import create_project

    create_project(db, "toy")
    counting = Counting(app)
    boundary = "dasipboundary"
    size = 50 * MB
    chunk = b"\0" * (256 * 1024)

    def upload(headers: str) -> tuple[int, bytes]:
        head = (f"POST /api/projects/toy/imports HTTP/1.1\r\nHost: 127.0.0.1\r\n{headers}"
                f"Content-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {size}\r\n\r\n").encode()
        first = _multipart_head(boundary)
        rest = size - len(first)  # exactly Content-Length bytes in all
        chunks = [chunk] * (rest // len(chunk)) + [b"\0" * (rest % len(chunk))]
        return _send_and_read(port, head + first, iter(chunks))

    with live(counting) as port:
        status, body = upload("")
        assert status == 401, body
        assert json.loads(body) == {"detail": "log in first"}
        assert counting.read < MB, counting.read
        # An annotator (a valid token, the wrong role) is refused as early.
        status, body = upload(f"Authorization: Bearer {tokens['a1']}\r\n")
        assert status == 403 and "researcher" in json.loads(body)["detail"]
        assert counting.read < MB, counting.read
    assert _files(spool_dir) == [] and _files(settings.uploads_dir) == []


def test_a_chunked_upload_is_cut_off_at_the_limit(app, db, settings, tokens, spool_dir) -> None:  # type: ignore[no-untyped-def]
    from app.api.limits import UPLOAD_ENVELOPE
    from app.services.projects import create_project

    create_project(db, "toy")
    app.state.settings = dataclasses.replace(settings, upload_max_bytes=100_000)
    limit = 100_000 + UPLOAD_ENVELOPE
    counting = Counting(app)
    boundary = "dasipboundary"
    piece = b"\0" * 65536
    chunked = b"%x\r\n%s\r\n" % (len(piece), piece)
    head = (f"POST /api/projects/toy/imports HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer "
            f"{tokens['researcher']}\r\nContent-Type: multipart/form-data; boundary={boundary}\r\n"
            "Transfer-Encoding: chunked\r\n\r\n").encode()
    first = _multipart_head(boundary)
    head += b"%x\r\n%s\r\n" % (len(first), first)
    with live(counting) as port:
        status, body = _send_and_read(port, head, iter([chunked] * 80))  # 5 MiB, never finished
    assert status == 413, body
    assert "limit" in json.loads(body)["detail"]
    assert limit < counting.read < limit + SLACK, counting.read
    assert _files(spool_dir) == [] and _files(settings.uploads_dir) == []


def test_upload_refusals_before_reading_in_process(app, db, settings, tokens) -> None:  # type: ignore[no-untyped-def]
    """Through the test client (one body message): a session without its CSRF token, and a declared
    Content-Length over the limit, are refused with nothing read; a good upload still goes through."""
    from app.services.projects import create_project

    create_project(db, "toy")
    counting = Counting(app)
    files = {"file": ("big.zip", b"\0" * (2 * MB))}
    users.create_user(db, "rita", "researcher", "rita password")
    session = client_for(counting)
    csrf = session.post("/api/auth/login", json={"username": "rita", "password": "rita password"}).json()["csrf_token"]
    counting.read = 0
    r = session.post("/api/projects/toy/imports", files=files)
    assert r.status_code == 403 and "CSRF" in r.json()["detail"]
    assert counting.read == 0
    app.state.settings = dataclasses.replace(settings, upload_max_bytes=100_000)
    r = session.post("/api/projects/toy/imports", files=files, headers={"X-CSRF-Token": csrf})
    assert r.status_code == 413 and r.json()["detail"] == "upload larger than the limit of 100000 bytes"
    assert counting.read == 0
    # Under the limit the upload is read and checked as before (an empty zip is a 400).
    r = client_for(counting, tokens["researcher"]).post("/api/projects/toy/imports", files={"file": ("e.zip", b"")})
    assert r.status_code == 400 and counting.read > 0


def test_json_bodies_have_a_limit_and_errors_do_not_echo_them(app, settings, tokens, toy_project) -> None:  # type: ignore[no-untyped-def]
    counting = Counting(app)
    c = client_for(counting, tokens["a1"])
    r = c.put("/api/frames/1/vote", content=b'{"label": "' + b"I" * (20 * MB) + b'"}',
              headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["detail"] == f"request body larger than the limit of {MB} bytes"
    assert counting.read == 0
    # Under the body limit a long label is refused by the model, without quoting it back.
    r = c.put("/api/frames/1/vote", json={"label": "I" * 500_000})
    assert r.status_code == 422 and len(r.content) < 300, r.content[:300]
    assert r.json()["detail"] == "label: String should have at most 16 characters"
    # Texts that every project listing repeats are bounded too.
    admin = client_for(app, tokens["admin"])
    r = admin.post("/api/projects", json={"name": "big", "title": "t" * 10_000})
    assert r.status_code == 422 and "title" in r.json()["detail"] and len(r.content) < 300
    r = admin.patch("/api/projects/toy", json={"description": "d" * 100_000})
    assert r.status_code == 422 and "description" in r.json()["detail"]
    assert all(len(p["title"]) <= 200 for p in admin.get("/api/projects").json())
    r = admin.post("/api/tokens", json={"name": "n" * 1000})
    assert r.status_code == 422 and "name" in r.json()["detail"]


def test_a_chunked_json_body_is_cut_off(app, tokens, toy_project) -> None:  # type: ignore[no-untyped-def]
    counting = Counting(app)
    piece = b" " * 65536
    head = (f"PUT /api/frames/1/vote HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {tokens['a1']}\r\n"
            "Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n").encode()
    with live(counting) as port:
        status, body = _send_and_read(port, head, iter([b"%x\r\n%s\r\n" % (len(piece), piece)] * 100))
    assert status == 413, body
    assert MB < counting.read < MB + SLACK, counting.read


def test_service_messages_are_cut_short(app, tokens) -> None:  # type: ignore[no-untyped-def]
    """A message that quotes the request (a name, a job parameter) is bounded whatever the route."""
    r = client_for(app, tokens["researcher"]).post("/api/jobs", json={"kind": "train-cnn", "params": {"x" * 900_000: 1}})
    assert r.status_code == 422 and len(r.json()["detail"]) <= 1000, len(r.content)


def test_the_login_form_is_bounded_too(app, db) -> None:  # type: ignore[no-untyped-def]
    counting = Counting(app)
    r = client_for(counting).post("/api/auth/login", files={"username": (None, "x"), "password": ("p", b"\0" * (3 * MB))})
    assert r.status_code == 413 and counting.read == 0
    assert security.SESSION_COOKIE not in r.headers.get("set-cookie", "")
