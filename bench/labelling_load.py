"""Load test of the labelling API: concurrent simulated annotators against a real `dasip serve` subprocess, on
SQLite and on PostgreSQL, with one or several server processes (`--workers`).

Two modes, one command each:

    # the closed loop of issue 23: each annotator repeats GET next -> GET the frame's image -> PUT vote for
    # --duration seconds; every (db, workers, annotators, think) point; bench/out/labelling_loop.json + .md;
    # the annotators are coroutines of bench/loadgen.py (`--client threads`: a thread and an httpx client each)
    .venv/bin/python bench/labelling_load.py --duration 20 [--annotators 1,10,50] [--think 0,1]
                                             [--db sqlite,postgres] [--workers 1,2] [--frames 3000]

    # drain: label until the queue is empty (flows "page" and "two-step" below); bench/out/labelling_load.json
    .venv/bin/python bench/labelling_load.py [--annotators 50] [--frames 600] [--think 0,1,2]
                                             [--db sqlite,postgres] [--flow page,two-step] [--workers 1]

Each annotator is a thread with its own HTTP connection and API token. Flow "loop" (the closed loop): GET
/api/projects/P/next, GET its image_url, PUT /api/frames/{id}/vote; `loop` is the time of those three requests
(think time excluded). Flow "page" (what static/js/label.js does): GET /api/projects/P, GET next once, then PUT
vote?next=1 whose answer carries the next frame, until that is null. Flow "two-step": PUT vote, then GET next.
`--think` seconds pass between a frame (its image, in the loop) arriving and the vote (a person needs a second or
more; 0 is a closed loop, the worst case).

Reported: loops or votes per second, p50/p99 latency per request kind, the server's CPU per request (the
supervisor and all its server processes, from /proc), the machine's load average, and violations: frames with
more than k votes, an annotator with two votes on a frame or handed a frame twice, votes acknowledged but not
stored (or the reverse), counters and consensus that disagree with the votes, and every non-2xx answer. In the
loop mode each (db, workers) pair gets one server and a fresh copy of one prepared database, and its points run
one after the other on it (the project is large enough not to run dry; a point that did says so). The server and
the annotators share this machine. The concurrency test (tests/app/test_concurrency.py) drives the same code.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# `dasip serve` with the serve, user and label command modules registered (the console script's entry point).
SERVE = (
    "import app.cli.commands_serve, app.cli.commands_users, app.cli.commands_labels; "
    "from app.cli import main; main()"
)
PG_ADMIN_DSN = "postgresql://postgres@127.0.0.1:5432/postgres"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    url: str
    pid: int

    def processes(self) -> list:  # type: ignore[type-arg]
        """The supervisor and every process under it (the server processes of --workers, a job worker)."""
        import psutil

        root = psutil.Process(self.pid)
        return [root, *root.children(recursive=True)]

    def cpu_seconds(self) -> float:
        """User + system CPU time the server's processes have used so far (a process that left is not counted:
        none does while a point runs)."""
        import psutil

        total = 0.0
        for proc in self.processes():
            try:
                times = proc.cpu_times()
            except psutil.NoSuchProcess:
                continue
            total += times.user + times.system
        return total


@contextlib.contextmanager
def live_server(env: dict[str, str], port: int | None = None, timeout: float = 600.0,
                workers: int | None = None, job_worker: bool = False) -> Iterator[Server]:
    """`dasip serve --no-worker --no-demo [--workers N]` in a subprocess, until /api/health answers 200 and
    every server process has started; yields it (base URL, supervisor pid), stops it afterwards. `workers` None:
    the command's default (one process per core); `job_worker`: with the embedded job worker."""
    import httpx

    port = port or free_port()
    url = f"http://127.0.0.1:{port}"
    extra = ["--workers", str(workers)] if workers is not None else []
    with tempfile.NamedTemporaryFile(prefix="dasip-serve-", suffix=".log") as log:
        proc = subprocess.Popen(
            [sys.executable, "-c", SERVE, "serve", "--host", "127.0.0.1", "--port", str(port),
             "--worker" if job_worker else "--no-worker", "--no-demo", *extra],
            env={**os.environ, **env}, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
        )
        try:
            deadline = time.monotonic() + timeout
            while True:
                if proc.poll() is not None:
                    tail = Path(log.name).read_text()[-2000:]
                    raise RuntimeError(f"dasip serve exited with {proc.returncode}: {tail}")
                try:
                    if httpx.get(f"{url}/api/health", timeout=5).status_code == 200 and _all_started(log.name, workers):
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError(f"dasip serve did not answer within {timeout} s")
                time.sleep(0.3)
            yield Server(url, proc.pid)
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _all_started(log_path: str, workers: int | None) -> bool:
    """Every server process has said "Application startup complete" (one answer proves only one of them)."""
    expected = workers if workers is not None else 1
    return Path(log_path).read_text(errors="replace").count("Application startup complete") >= expected


@dataclass
class AnnotatorLog:
    name: str
    frames: list[int] = field(default_factory=list)  # in the order the queue handed them out
    votes: dict[int, str] = field(default_factory=dict)  # frame id -> label, for every 200 answer
    # project: GET the project (the page's first request); next: GET next; vote: PUT vote (with ?next=1 in the
    # page flow); wait: from sending a vote to holding the next frame (what the annotator waits for: one request
    # in the page flow, two in the two-step flow).
    # loop flow: image (GET the image), loop (next + image + vote, think time excluded).
    latencies: dict[str, list[float]] = field(
        default_factory=lambda: {"project": [], "next": [], "vote": [], "wait": [], "image": [], "loop": []}
    )
    errors: list[str] = field(default_factory=list)
    ran_dry: bool = False  # the queue had nothing left for this annotator before the time was up


FLOWS = ("page", "two-step", "loop")


def annotate_loop(client, project: str, letters: str, rng: random.Random, think: float, log: AnnotatorLog,
                  until: float) -> None:  # type: ignore[no-untyped-def]
    """The closed loop: GET next, GET the image, (think), PUT vote, until time.monotonic() passes `until`."""
    while time.monotonic() < until:
        t0 = time.perf_counter()
        r = client.get(f"/api/projects/{project}/next")
        t1 = time.perf_counter()
        log.latencies["next"].append(t1 - t0)
        if r.status_code == 204:
            log.ran_dry = True
            return
        if r.status_code != 200:
            log.errors.append(f"next {r.status_code} {r.text[:200]}")
            continue
        frame = r.json()
        log.frames.append(frame["id"])
        img = client.get(frame["image_url"])
        t2 = time.perf_counter()
        log.latencies["image"].append(t2 - t1)
        if img.status_code != 200 or not img.content:
            log.errors.append(f"image {frame['id']} {img.status_code}")
        if think:
            time.sleep(rng.uniform(0.5, 1.5) * think)
        label = rng.choice(letters)
        t3 = time.perf_counter()
        v = client.put(f"/api/frames/{frame['id']}/vote", json={"label": label})
        t4 = time.perf_counter()
        log.latencies["vote"].append(t4 - t3)
        log.latencies["loop"].append((t2 - t0) + (t4 - t3))
        if v.status_code == 200:
            log.votes[frame["id"]] = label
        else:
            log.errors.append(f"vote {frame['id']} {v.status_code} {v.text[:200]}")


def annotate(url: str, project: str, name: str, token: str, letters: str, seed: int, think: float,
             start: threading.Event, log: AnnotatorLog, max_votes: int | None = None, flow: str = "page",
             deadline: list[float] | None = None) -> None:
    """One annotator until the queue is empty for them (or, flow "loop", until time.monotonic() passes
    deadline[0], set when the start is given). flow "page" is what
    the labelling page does: GET next once (after GET project, as the page does), then PUT vote?next=1, whose
    answer carries the next frame. "two-step": GET next, then PUT vote and GET next for each frame. "loop":
    annotate_loop."""
    import httpx

    rng = random.Random(seed)
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=60) as client:
        if flow == "loop":
            start.wait()
            if think:
                time.sleep(rng.uniform(0, think))
            annotate_loop(client, project, letters, rng, think, log, deadline[0] if deadline else math.inf)
            return

        def get_next() -> dict | None:
            t0 = time.perf_counter()
            r = client.get(f"/api/projects/{project}/next")
            log.latencies["next"].append(time.perf_counter() - t0)
            if r.status_code not in (200, 204):
                log.errors.append(f"next {r.status_code} {r.text[:200]}")
            return r.json() if r.status_code == 200 else None

        start.wait()
        if think:
            time.sleep(rng.uniform(0, think))  # people do not all start in the same millisecond
        if flow == "page":  # the page reads the project (label set, progress) before its first GET next
            t0 = time.perf_counter()
            r = client.get(f"/api/projects/{project}")
            log.latencies["project"].append(time.perf_counter() - t0)
            if r.status_code != 200:
                log.errors.append(f"project {r.status_code} {r.text[:200]}")
        frame = get_next()
        while frame is not None and (max_votes is None or len(log.votes) < max_votes):
            log.frames.append(frame["id"])
            if think:
                time.sleep(rng.uniform(0.5, 1.5) * think)
            label = rng.choice(letters)
            query = "?next=1" if flow == "page" else ""
            t0 = time.perf_counter()
            r = client.put(f"/api/frames/{frame['id']}/vote{query}", json={"label": label})
            log.latencies["vote"].append(time.perf_counter() - t0)
            if r.status_code == 200:
                log.votes[frame["id"]] = label
            else:
                log.errors.append(f"vote {frame['id']} {r.status_code} {r.text[:200]}")
            # A refused vote (the page: a 409 toast) goes on with GET next in either flow.
            frame = r.json()["next"] if flow == "page" and r.status_code == 200 else get_next()
            log.latencies["wait"].append(time.perf_counter() - t0)


def run_annotators(url: str, project: str, tokens: dict[str, str], letters: str = "INGCE", think: float = 0.0,
                   seed: int = 0, max_votes: int | None = None, flow: str = "page",
                   duration: float | None = None) -> tuple[list[AnnotatorLog], float]:
    """All annotators at once (threads); returns their logs and the wall time. `duration`: flow "loop" stops
    starting loops after that many seconds (each annotator finishes the loop it is in)."""
    start = threading.Event()
    deadline = [math.inf]  # set just before the start: the threads read it once it is given
    logs = [AnnotatorLog(name) for name in tokens]
    threads = [
        threading.Thread(target=annotate, args=(url, project, log.name, tokens[log.name], letters, seed + i, think,
                                                start, log, max_votes, flow, deadline), daemon=True)
        for i, log in enumerate(logs)
    ]
    for t in threads:
        t.start()
    time.sleep(0.2)
    t0 = time.perf_counter()
    deadline[0] = time.monotonic() + duration if duration is not None else math.inf
    start.set()
    for t in threads:
        t.join()
    return logs, time.perf_counter() - t0


def smooth_frames(rng: np.random.Generator, steps: int, size: int) -> np.ndarray:
    """(steps, size, size, 3) uint8 frames that compress like camera images (a shaded floor, a moving block),
    each one distinct: random noise would make every PNG ten times larger than a real frame."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    base = rng.uniform(60, 200, size=3).astype(np.float32)
    out = np.empty((steps, size, size, 3), np.uint8)
    for t in range(steps):
        img = base + 40 * np.stack([xx, yy, (xx + yy) / 2], axis=-1) + 10 * np.sin(6 * xx + t / 7)[..., None]
        cx, cy = int((0.2 + 0.6 * t / max(1, steps)) * size), int(rng.uniform(0.3, 0.7) * size)
        img[max(0, cy - size // 10):cy + size // 10, max(0, cx - size // 10):cx + size // 10] = (200, 40, 40)
        out[t] = np.clip(img, 0, 255).astype(np.uint8)
        out[t, 0, :3] = rng.integers(0, 255, size=(3, 3))  # a few pixels that make each frame unique
    return out


def write_store(path: Path, episodes: int, steps: int, size: int = 32, smooth: bool = False) -> Path:
    """A synthetic episode store (distinct images, oracle phases); `smooth`: camera-like images (smooth_frames)
    instead of random noise."""
    from policy.episodes import EpisodeWriter

    rng = np.random.default_rng(0)
    cut = np.linspace(0, steps, 5).astype(int)
    phase = np.zeros(steps, np.uint8)
    for code, (a, b) in zip([0, 1, 4, 5], zip(cut[:-1], cut[1:], strict=True), strict=True):
        phase[a:b] = code
    with EpisodeWriter(path, attrs={"env": "bench", "fps": 10, "phase_letters": "INGSCE"}) as w:
        for e in range(episodes):
            img = (smooth_frames(rng, steps, size) if smooth
                   else rng.integers(0, 255, size=(steps, size, size, 3), dtype=np.uint8))
            w.add_episode({"img": img, "action": np.zeros((steps, 2), np.float32), "phase": phase},
                          info={"seed": e})
    return path


def prepare(settings, store: Path, project: str, annotators: int, every: int = 1, k: int = 3) -> dict[str, str]:  # type: ignore[no-untyped-def]
    """Migrate, import the store into `project`, create annotators with API tokens (no argon2 on the hot path)."""
    from app.core.db import get_database, migrate
    from app.services import users
    from app.services.imports import import_path
    from app.services.projects import create_project

    migrate(settings)
    db = get_database(settings)
    create_project(db, project, k=k)
    import_path(db, settings, project, store, every=every, adaptive=False)
    tokens = {}
    for i in range(annotators):
        user = users.create_user(db, f"load-{i:03d}", "annotator", None)
        tokens[user.name] = users.create_token(db, user.id, "load")[0]
    return tokens


def check(db, project: str, logs: list[AnnotatorLog], k: int) -> dict[str, int]:  # type: ignore[no-untyped-def]
    """Exactly-k and no lost or duplicated votes: the DB against what the clients were told."""
    from sqlmodel import select

    from app.models import Frame, User, Vote
    from app.services.projects import get_project
    from app.services.votes import consensus_mismatches

    with db.read() as s:
        proj = get_project(s, project)
        rows = s.exec(
            select(Vote.frame_id, User.name, Vote.label, Vote.slot).join(User, User.id == Vote.user_id)
            .join(Frame, Frame.id == Vote.frame_id).where(Frame.project_id == proj.id)
        ).all()
        frames = s.exec(select(Frame.id, Frame.n_votes).where(Frame.project_id == proj.id)).all()
    told = {(log.name, fid, label) for log in logs for fid, label in log.votes.items()}
    stored = {(name, fid, label) for fid, name, label, _slot in rows}
    per_frame: dict[int, list[tuple[str, int]]] = {}
    for fid, name, _label, slot in rows:
        per_frame.setdefault(fid, []).append((name, slot))
    return {
        "frames": len(frames),
        "votes_stored": len(rows),
        "votes_acknowledged": len(told),
        "lost": len(told - stored),
        "unacknowledged": len(stored - told),
        "frames_not_exactly_k": sum(
            1 for fid, _n in frames
            if len(per_frame.get(fid, [])) != k or len({u for u, _ in per_frame.get(fid, [])}) != k
            or sorted(s for _, s in per_frame.get(fid, [])) != list(range(k))
        ),
        "counter_mismatches": sum(1 for fid, n in frames if n != len(per_frame.get(fid, []))),
        "consensus_mismatches": len(consensus_mismatches(db, proj.id)),
        "repeat_frames": sum(len(log.frames) - len(set(log.frames)) for log in logs),
        "errors": sum(len(log.errors) for log in logs),
    }


def percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0, "p50_ms": float("nan"), "p99_ms": float("nan")}
    arr = np.asarray(values) * 1000
    return {"n": len(values), "p50_ms": round(float(np.percentile(arr, 50)), 2),
            "p99_ms": round(float(np.percentile(arr, 99)), 2)}


@contextlib.contextmanager
def database(kind: str, data_dir: Path) -> Iterator[str]:
    """A throwaway database URL of the given kind."""
    if kind == "sqlite":
        yield f"sqlite:///{data_dir / 'dasip.db'}"
        return
    import psycopg

    name = f"dasip_load_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    finally:
        from app.core.db import forget_databases

        forget_databases()
        with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def load_average() -> list[float]:
    """The machine's 1, 5 and 15 minute load averages (what `uptime` prints)."""
    return [round(x, 2) for x in os.getloadavg()]


def bench_one(kind: str, annotators: int, frames: int, think: float, k: int = 3, flow: str = "page",
              workers: int = 1) -> dict:
    """Drain mode: one fresh project and server, labelled until the queue is empty."""
    import dataclasses

    from app.core.config import Settings
    from app.core.db import get_database

    tmp = Path(tempfile.mkdtemp(prefix="dasip-load-"))
    try:
        steps = 100
        episodes = max(1, frames // steps)
        store = write_store(tmp / "store", episodes, steps)
        with database(kind, tmp / "data") as url:
            settings = dataclasses.replace(Settings.from_env(), data_dir=tmp / "data", database_url=url, demo=False)
            tokens = prepare(settings, store, "load", annotators, every=1, k=k)
            with live_server(_server_env(settings.data_dir, url), workers=workers) as server:
                load_before = load_average()
                cpu0 = server.cpu_seconds()
                logs, wall = run_annotators(server.url, "load", tokens, think=think, flow=flow)
                cpu = server.cpu_seconds() - cpu0
                load_after = load_average()
            result = check(get_database(settings), "load", logs, k)
        lat = {kind_: [x for log in logs for x in log.latencies[kind_]] for kind_ in ("project", "next", "vote", "wait")}
        n_requests = len(lat["project"]) + len(lat["next"]) + len(lat["vote"])
        n_votes = sum(len(log.votes) for log in logs)
        return {
            "db": kind, "flow": flow, "workers": workers, "annotators": annotators, "frames": episodes * steps, "k": k,
            "think_s": think, "wall_s": round(wall, 2), "requests": n_requests,
            "requests_per_s": round(n_requests / wall, 1),
            "votes_per_s": round(n_votes / wall, 1), "next": percentiles(lat["next"]), "vote": percentiles(lat["vote"]),
            "wait": percentiles(lat["wait"]), "project": percentiles(lat["project"]),
            "all": percentiles(lat["project"] + lat["next"] + lat["vote"]),
            "server_cpu_ms_per_request": round(1000 * cpu / max(1, n_requests), 2),
            "server_cpu_ms_per_vote": round(1000 * cpu / max(1, n_votes), 2),
            "load_average_before": load_before, "load_average_after": load_after, "check": result,
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _server_env(data_dir: Path, url: str) -> dict[str, str]:
    return {"DASIP_DATA_DIR": str(data_dir), "DASIP_DATABASE_URL": url, "DASIP_DEMO": "0",
            "DASIP_ADMIN_PASSWORD": "bench-admin-pw"}


# ------------------------------------------------------------------------------------------ the closed loop


def violations(db, project: str, logs: list[AnnotatorLog], k: int) -> dict[str, int]:  # type: ignore[no-untyped-def]
    """What must never happen, for a project labelled part of the way: a frame with more than k votes, an
    annotator with two votes on a frame or handed a frame again after voting it, a vote acknowledged but not
    stored (or stored but never acknowledged), counters or consensus that disagree with the votes, any non-2xx
    answer. `logs` are all the logs of the run so far (an annotator's name may appear in several)."""
    from sqlmodel import select

    from app.models import Frame, User, Vote
    from app.services.projects import get_project
    from app.services.votes import consensus_mismatches

    with db.read() as s:
        proj = get_project(s, project)
        rows = s.exec(
            select(Vote.frame_id, User.name, Vote.label).join(User, User.id == Vote.user_id)
            .join(Frame, Frame.id == Vote.frame_id).where(Frame.project_id == proj.id)
        ).all()
        frames = s.exec(select(Frame.id, Frame.n_votes).where(Frame.project_id == proj.id)).all()
    per_frame: dict[int, list[str]] = {}
    for fid, name, _label in rows:
        per_frame.setdefault(fid, []).append(name)
    told = {(log.name, fid, label) for log in logs for fid, label in log.votes.items()}
    stored = {(name, fid, label) for fid, name, label in rows}
    handed: dict[str, list[int]] = {}
    for log in logs:
        handed.setdefault(log.name, []).extend(log.frames)
    return {
        "votes_stored": len(rows),
        "frames_over_k": sum(1 for names in per_frame.values() if len(names) > k),
        "annotator_twice": sum(len(names) - len(set(names)) for names in per_frame.values()),
        "handed_twice": sum(len(fids) - len(set(fids)) for fids in handed.values()),
        "lost": len(told - stored),
        "unacknowledged": len(stored - told),
        "counter_mismatches": sum(1 for fid, n in frames if n != len(per_frame.get(fid, []))),
        "consensus_mismatches": len(consensus_mismatches(db, proj.id)),
        "errors": sum(len(log.errors) for log in logs),
    }


@contextlib.contextmanager
def database_copy(kind: str, template_url: str, name: str) -> Iterator[str]:
    """A copy of a prepared database (SQLite: the file, through the backup API; PostgreSQL: CREATE DATABASE
    ... TEMPLATE), so every server starts from the same state without importing again."""
    from app.core.db import forget_databases

    forget_databases()  # no pooled connection may stay on the template
    if kind == "sqlite":
        import sqlite3

        src_path = Path(template_url.removeprefix("sqlite:///"))
        dest_path = src_path.with_name(f"{name}.db")
        with contextlib.closing(sqlite3.connect(src_path)) as src, contextlib.closing(sqlite3.connect(dest_path)) as dst:
            src.backup(dst)
        try:
            yield f"sqlite:///{dest_path}"
        finally:
            forget_databases()
            for suffix in ("", "-wal", "-shm"):
                Path(f"{dest_path}{suffix}").unlink(missing_ok=True)
        return
    import psycopg

    template = template_url.rsplit("/", 1)[1]
    copy = f"{template}_{name}"
    with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{copy}" TEMPLATE "{template}"')
    try:
        yield template_url.rsplit("/", 1)[0] + "/" + copy
    finally:
        forget_databases()
        with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{copy}" WITH (FORCE)')


def _process_cpu() -> float:
    t = os.times()
    return t.user + t.system


def loop_point(server: Server, db, tokens: dict[str, str], annotators: int, think: float, duration: float,  # type: ignore[no-untyped-def]
               seed: int, history: list[AnnotatorLog], k: int, generator: str = "async") -> dict:
    """One point of the closed loop on a running server; `history` collects every log of that server's run.
    `generator`: "async" (bench/loadgen.py, one event loop) or "threads" (a thread and an httpx client each)."""
    from bench import loadgen

    subset = dict(list(tokens.items())[:annotators])
    load_before, cpu0, client0 = load_average(), server.cpu_seconds(), _process_cpu()
    if generator == "async":
        logs = [AnnotatorLog(name) for name in subset]
        wall = loadgen.run_loop(server.url, "load", subset, logs, "INGCE", think, seed, duration)
    else:
        logs, wall = run_annotators(server.url, "load", subset, think=think, seed=seed, flow="loop",
                                    duration=duration)
    cpu, client = server.cpu_seconds() - cpu0, _process_cpu() - client0
    load_after = load_average()
    history.extend(logs)
    lat = {name: [x for log in logs for x in log.latencies[name]] for name in ("next", "image", "vote", "loop")}
    n_requests = len(lat["next"]) + len(lat["image"]) + len(lat["vote"])
    n_loops = len(lat["loop"])
    return {
        "annotators": annotators, "think_s": think, "duration_s": duration, "wall_s": round(wall, 2), "generator": generator,
        "loops": n_loops, "loops_per_s": round(n_loops / wall, 1), "requests": n_requests,
        "loop": percentiles(lat["loop"]), "next": percentiles(lat["next"]), "image": percentiles(lat["image"]),
        "vote": percentiles(lat["vote"]),
        "server_cpu_ms_per_request": round(1000 * cpu / max(1, n_requests), 2),
        "server_cpu_ms_per_loop": round(1000 * cpu / max(1, n_loops), 2),
        "server_cores_busy": round(cpu / wall, 2), "client_cores_busy": round(client / wall, 2),
        "ran_dry": sum(log.ran_dry for log in logs),
        "load_average_before": load_before, "load_average_after": load_after,
        "violations": violations(db, "load", history, k),
    }


def bench_loop(kind: str, workers_list: list[int], annotators_list: list[int], thinks: list[float],
               duration: float, frames: int, image_size: int = 256, k: int = 3,
               on_row: Callable[[dict], None] | None = None, client: str = "async") -> list[dict]:
    """Every (workers, think, annotators) point of one database kind; one server per workers count. `on_row`
    sees each row as soon as it is measured (the command writes its files after every point)."""
    import dataclasses

    from app.core.config import Settings
    from app.core.db import get_database

    tmp = Path(tempfile.mkdtemp(prefix="dasip-loop-"))
    rows: list[dict] = []
    try:
        steps = 100
        store = write_store(tmp / "store", max(1, frames // steps), steps, size=image_size, smooth=True)
        data_dir = tmp / "data"
        with database(kind, data_dir) as template_url:
            base = dataclasses.replace(Settings.from_env(), data_dir=data_dir, database_url=template_url, demo=False)
            tokens = prepare(base, store, "load", max(annotators_list), every=1, k=k)
            sizes = [p.stat().st_size for p in base.frames_dir.rglob("*.*")]
            files = {"files": len(sizes), "mean_bytes": int(np.mean(sizes)) if sizes else 0,
                     "format": sorted({p.suffix for p in base.frames_dir.rglob("*.*")})}
            for workers in workers_list:
                with database_copy(kind, template_url, f"w{workers}") as url:
                    db = get_database(dataclasses.replace(base, database_url=url))
                    history: list[AnnotatorLog] = []
                    print(f"{kind}: --workers {workers}: starting the server", flush=True)
                    with live_server(_server_env(data_dir, url), workers=workers) as server:
                        for think in thinks:
                            for n in annotators_list:
                                print(f"{kind}: --workers {workers}, {n} annotators, think {think} s ...", flush=True)
                                row = loop_point(server, db, tokens, n, think, duration, len(rows), history, k,
                                                 client)
                                rows.append({"db": kind, "workers": workers, "frames": frames, "k": k,
                                             "image_files": files, **row})
                                if on_row is not None:
                                    on_row(rows[-1])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows


# ------------------------------------------------------------------------------------------ CPU per request


class _ServerClock:
    """ASGI wrapper that adds up the process CPU time spent inside the app, per request kind. The client awaits
    each answer before it sends the next request, so that time is the server's alone (thread-pool work
    included: process time counts every thread)."""

    def __init__(self, app) -> None:  # type: ignore[no-untyped-def]
        self.app = app
        self.cpu: dict[str, list[float]] = {"next": [], "image": [], "vote": []}

    async def __call__(self, scope, receive, send) -> None:  # type: ignore[no-untyped-def]
        t0 = time.process_time()
        await self.app(scope, receive, send)
        path = scope.get("path", "")
        kind = "next" if path.endswith("/next") else "image" if path.endswith("/image") else "vote"
        self.cpu[kind].append(time.process_time() - t0)


def cpu_per_request(kind: str, loops: int, frames: int = 1000, image_size: int = 256, top: int = 0) -> dict:
    """The server's CPU per next, image and vote request, in this process (no HTTP server, no other load in
    the process): `loops` closed loops by 3 annotators in turn, after a warm-up. `top` > 0: also cProfile's
    heaviest functions (cumulative)."""
    import asyncio
    import cProfile
    import dataclasses
    import io
    import pstats

    import httpx

    from app.core.config import Settings
    from app.main import create_app

    tmp = Path(tempfile.mkdtemp(prefix="dasip-cpu-"))
    try:
        store = write_store(tmp / "store", max(1, frames // 100), 100, size=image_size, smooth=True)
        with database(kind, tmp / "data") as url:
            settings = dataclasses.replace(Settings.from_env(), data_dir=tmp / "data", database_url=url, demo=False)
            tokens = list(prepare(settings, store, "load", 3, every=1, k=3).values())
            clock = _ServerClock(create_app(settings, run_migrations=False))

            async def run(n: int) -> None:
                transport = httpx.ASGITransport(app=clock)
                clients = [httpx.AsyncClient(transport=transport, base_url="http://bench",
                                             headers={"Authorization": f"Bearer {t}"}) for t in tokens]
                for i in range(n):
                    c = clients[i % len(clients)]
                    frame = (await c.get("/api/projects/load/next")).json()
                    assert (await c.get(frame["image_url"])).status_code == 200
                    r = await c.put(f"/api/frames/{frame['id']}/vote", json={"label": "N"})
                    assert r.status_code == 200, r.text

            asyncio.run(run(min(50, loops)))  # warm-up: imports, pools, statement caches, the login cache
            for values in clock.cpu.values():
                values.clear()
            profiler = cProfile.Profile() if top else None
            if profiler:
                profiler.enable()
            asyncio.run(run(loops))
            if profiler:
                profiler.disable()
        out: dict = {"db": kind, "loops": loops, "frames": frames,
                     **{f"{name}_cpu_ms": round(1000 * float(np.mean(v)), 3) for name, v in clock.cpu.items()},
                     "profiled": bool(profiler)}
        if profiler:
            buf = io.StringIO()
            pstats.Stats(profiler, stream=buf).sort_stats("cumulative").print_stats(top)
            out["profile"] = buf.getvalue()
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _pp(stats: dict) -> str:
    return f"{stats['p50_ms']}/{stats['p99_ms']}" if stats["n"] else "–"


def loop_table(rows: list[dict], command: str) -> str:
    image = rows[0]["image_files"] if rows else {}
    lines = [
        f"Closed loop (GET next, GET image, PUT vote), `{command}`: each annotator its own token and keep-alive "
        f"connection ({'one event loop, bench/loadgen.py' if rows and rows[0].get('generator') == 'async' else 'a thread and an httpx client each'}), "
        f"k={rows[0]['k'] if rows else 3}, {rows[0]['frames'] if rows else 0} frames "
        f"({image.get('format')}, mean {image.get('mean_bytes')} bytes), `dasip serve --no-worker --workers N`, "
        f"server and load generator on this machine ({os.cpu_count()} cores, shared). loop = the three requests "
        "(think time excluded); CPU ms/req = the server's processes' CPU per request; cores = server CPU seconds "
        "per second (client: the load generator's); load = the 1-minute load average before/after; violations: frames over k / an annotator "
        "twice on a frame (stored or handed) / votes lost or unacknowledged / errors.",
        "",
        "| DB | workers | annotators | think s | loops/s | loop p50/p99 ms | next p99 | image p99 | vote p99 "
        "| CPU ms/req | server cores | client cores | load | over k | twice | lost | errors |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        v = r["violations"]
        dry = " (ran dry)" if r["ran_dry"] else ""
        lines.append(
            f"| {r['db']} | {r['workers']} | {r['annotators']} | {r['think_s']} | {r['loops_per_s']}{dry} "
            f"| {_pp(r['loop'])} | {r['next']['p99_ms']} | {r['image']['p99_ms']} | {r['vote']['p99_ms']} "
            f"| {r['server_cpu_ms_per_request']} | {r['server_cores_busy']} | {r.get('client_cores_busy', '–')} "
            f"| {r['load_average_before'][0]}/{r['load_average_after'][0]} | {v['frames_over_k']} "
            f"| {v['annotator_twice'] + v['handed_twice']} | {v['lost'] + v['unacknowledged']} | {v['errors']} |"
        )
    return "\n".join(lines) + "\n"


def drain_table(rows: list[dict], annotators: int) -> str:
    lines = [
        f"Labelling load: {annotators} concurrent annotators (threads), against `dasip serve --workers N`, k=3, on "
        f"this machine ({os.cpu_count()} cores, shared). wait = from sending a vote to holding the next frame; "
        "load = the 1-minute load average before/after the run.",
        "",
        "| DB | flow | workers | think s | votes | wall s | req/s | votes/s | wait p50/p99 ms | project p50/p99 ms "
        "| next p50/p99 ms | vote p50/p99 ms | all req p50/p99 ms | server CPU ms/req | ms/vote | load | exactly-k "
        "| lost | errors |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        c = r["check"]
        lines.append(
            f"| {r['db']} | {r['flow']} | {r['workers']} | {r['think_s']} | {c['votes_stored']} | {r['wall_s']} "
            f"| {r['requests_per_s']} | {r['votes_per_s']} | {_pp(r['wait'])} | {_pp(r['project'])} | {_pp(r['next'])} "
            f"| {_pp(r['vote'])} | {_pp(r['all'])} | {r['server_cpu_ms_per_request']} | {r['server_cpu_ms_per_vote']} "
            f"| {r['load_average_before'][0]}/{r['load_average_after'][0]} "
            f"| {'yes' if c['frames_not_exactly_k'] == 0 else 'NO'} | {c['lost']} | {c['errors']} |"
        )
    return "\n".join(lines) + "\n"


def _write(name: str, rows: list[dict], table: str) -> None:
    out = ROOT / "bench" / "out"
    out.mkdir(parents=True, exist_ok=True)
    for suffix, text in ((".json", json.dumps(rows, indent=2)), (".md", table)):
        tmp = out / f"{name}{suffix}.tmp"
        tmp.write_text(text)
        tmp.replace(out / f"{name}{suffix}")


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=0.0,
                    help="seconds per point: the closed loop (GET next, image, PUT vote); 0: drain the queue")
    ap.add_argument("--annotators", default=None, help="comma-separated (default: 1,10,50 in the loop, 50 draining)")
    ap.add_argument("--frames", type=int, default=None, help="frames in the project, each needs k=3 votes "
                    "(default: 3000 in the loop, 600 draining)")
    ap.add_argument("--think", type=str, default=None, help="comma-separated think times in seconds "
                    "(default: 0,1 in the loop, 0,1,2 draining)")
    ap.add_argument("--db", default="sqlite,postgres")
    ap.add_argument("--workers", default=None, help="comma-separated server process counts (default: 1,2 in "
                    "the loop, 1 draining)")
    ap.add_argument("--image-size", type=int, default=256, help="frame side in pixels (the loop)")
    ap.add_argument("--client", choices=("async", "threads"), default="async",
                    help="the loop's load generator: async (bench/loadgen.py, light) or threads (httpx per thread)")
    ap.add_argument("--cpu", type=int, default=0, help="LOOPS: instead, the server's CPU per next, image and "
                    "vote request in this process (no HTTP server), over LOOPS loops; bench/out/labelling_cpu.*")
    ap.add_argument("--profile", type=int, default=0, help="with --cpu: also cProfile's heaviest N functions")
    ap.add_argument("--flow", default="page", help="draining only, comma-separated: page (vote?next=1, what the "
                    "labelling page does) and/or two-step (vote, then GET next: the flow before ?next=1)")
    args = ap.parse_args()
    if args.cpu:
        rows = [cpu_per_request(kind, args.cpu, frames=args.frames or 1000, image_size=args.image_size,
                                top=args.profile) for kind in args.db.split(",")]
        lines = ["Server CPU per request in one process (`bench/labelling_load.py " + " ".join(sys.argv[1:])
                 + "`), ms, mean over the loops" + (" (under cProfile: inflated)" if args.profile else "") + ":",
                 "", "| DB | next | image | vote |", "|---|---|---|---|"]
        lines += [f"| {r['db']} | {r['next_cpu_ms']} | {r['image_cpu_ms']} | {r['vote_cpu_ms']} |" for r in rows]
        table = "\n".join(lines) + "\n"
        _write("labelling_cpu", rows, table)
        print(table)
        for r in rows:
            print(r.get("profile", ""))
        return
    loop = args.duration > 0
    annotators = _ints(args.annotators or ("1,10,50" if loop else "50"))
    thinks = [float(x) for x in (args.think or ("0,1" if loop else "0,1,2")).split(",")]
    workers = _ints(args.workers or ("1,2" if loop else "1"))
    frames = args.frames or (3000 if loop else 600)
    if min(annotators + workers) < 1:
        ap.error("--annotators and --workers: at least 1")
    if loop:
        command = "bench/labelling_load.py " + " ".join(sys.argv[1:])
        rows: list[dict] = []

        def keep(row: dict) -> None:  # a run cut short still leaves every point it measured
            rows.append(row)
            _write("labelling_loop", rows, loop_table(rows, command))

        for kind in args.db.split(","):
            bench_loop(kind, workers, annotators, thinks, args.duration, frames, args.image_size, on_row=keep,
                       client=args.client)
        print(loop_table(rows, command))
        return
    flows = args.flow.split(",")
    for flow in flows:
        if flow not in ("page", "two-step"):
            ap.error(f"--flow: {flow!r} is not one of page, two-step")
    rows = []  # type: ignore[no-redef]
    for kind in args.db.split(","):
        for w in workers:
            for think in thinks:
                for flow in flows:
                    for n in annotators:
                        print(f"{kind}: --workers {w}, {n} annotators, think {think} s, flow {flow} ...", flush=True)
                        rows.append(bench_one(kind, n, frames, think, flow=flow, workers=w))
    table = drain_table(rows, max(annotators))
    _write("labelling_load", rows, table)
    print(table)


if __name__ == "__main__":
    main()
