"""A light load generator for the closed labelling loop: every annotator a coroutine with its own keep-alive
HTTP/1.1 connection and API token, all on one asyncio event loop.

bench/labelling_load.py's thread-per-annotator client (httpx) spends about as much CPU per request as the server
does, and on a 2-core machine it then takes the core the server would use; this client writes the request
bytes itself and reads Content-Length framed answers (what uvicorn sends for the studio's JSON and image
routes), so the measured loop is the server's. The loop is the same: GET next, GET the image, (think), PUT vote.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import random
import time
from urllib.parse import urlsplit


class HttpError(Exception):
    """An answer this client cannot read (no Content-Length, a closed connection)."""


class Connection:
    """One keep-alive connection; requests go one at a time, as a person's browser tab sends them."""

    def __init__(self, url: str, token: str) -> None:
        parts = urlsplit(url)
        self.host, self.port = parts.hostname or "127.0.0.1", parts.port or 80
        self.auth = f"Authorization: Bearer {token}\r\n".encode()
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def open(self) -> None:
        self.reader, self.writer = await asyncio.open_connection(self.host, self.port)

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            with contextlib.suppress(OSError):
                await self.writer.wait_closed()

    async def request(self, method: str, path: str, body: bytes | None = None) -> tuple[int, bytes]:
        if self.reader is None or self.writer is None:
            await self.open()
        assert self.reader is not None and self.writer is not None
        head = f"{method} {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n".encode() + self.auth
        if body is not None:
            head += f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n".encode()
        self.writer.write(head + b"\r\n" + (body or b""))
        raw = await self.reader.readuntil(b"\r\n\r\n")
        lines = raw.decode("latin-1").split("\r\n")
        status = int(lines[0].split(" ", 2)[1])
        length = None
        for line in lines[1:]:
            name, _, value = line.partition(":")
            if name.strip().lower() == "content-length":
                length = int(value)
            elif name.strip().lower() == "transfer-encoding":
                raise HttpError(f"{method} {path}: a chunked answer (this client reads Content-Length only)")
        if length is None:
            if status in (204, 304):
                return status, b""
            raise HttpError(f"{method} {path}: an answer without Content-Length")
        return status, await self.reader.readexactly(length) if length else b""


async def annotate_loop(url: str, project: str, token: str, letters: str, seed: int, think: float, log,  # type: ignore[no-untyped-def]
                        start: asyncio.Event, deadline: list[float]) -> None:
    """bench/labelling_load.annotate_loop on this client: fills the same AnnotatorLog."""
    rng = random.Random(seed)
    conn = Connection(url, token)
    await conn.open()
    try:
        await start.wait()
        if think:
            await asyncio.sleep(rng.uniform(0, think))
        while time.monotonic() < deadline[0]:
            t0 = time.perf_counter()
            status, body = await conn.request("GET", f"/api/projects/{project}/next")
            t1 = time.perf_counter()
            log.latencies["next"].append(t1 - t0)
            if status == 204:
                log.ran_dry = True
                return
            if status != 200:
                log.errors.append(f"next {status} {body[:200]!r}")
                continue
            frame = json.loads(body)
            log.frames.append(frame["id"])
            status, img = await conn.request("GET", frame["image_url"])
            t2 = time.perf_counter()
            log.latencies["image"].append(t2 - t1)
            if status != 200 or not img:
                log.errors.append(f"image {frame['id']} {status}")
            if think:
                await asyncio.sleep(rng.uniform(0.5, 1.5) * think)
            label = rng.choice(letters)
            t3 = time.perf_counter()
            status, body = await conn.request("PUT", f"/api/frames/{frame['id']}/vote",
                                              json.dumps({"label": label}).encode())
            t4 = time.perf_counter()
            log.latencies["vote"].append(t4 - t3)
            log.latencies["loop"].append((t2 - t0) + (t4 - t3))
            if status == 200:
                log.votes[frame["id"]] = label
            else:
                log.errors.append(f"vote {frame['id']} {status} {body[:200]!r}")
    except (OSError, HttpError, asyncio.IncompleteReadError) as exc:
        log.errors.append(f"connection: {exc}")
    finally:
        await conn.close()


def run_loop(url: str, project: str, tokens: dict[str, str], logs: list, letters: str, think: float, seed: int,  # type: ignore[type-arg]
             duration: float) -> float:
    """Every annotator's loop at once for `duration` seconds; fills `logs` (one per token, in order) and
    returns the wall time from the start signal to the last loop's end."""

    async def main() -> float:
        start = asyncio.Event()
        deadline = [math.inf]
        tasks = [asyncio.create_task(annotate_loop(url, project, tokens[log.name], letters, seed + i, think, log,
                                                   start, deadline))
                 for i, log in enumerate(logs)]
        await asyncio.sleep(0.3)  # every connection open before the clock starts
        t0 = time.perf_counter()
        deadline[0] = time.monotonic() + duration
        start.set()
        await asyncio.gather(*tasks)
        return time.perf_counter() - t0

    return asyncio.run(main())
