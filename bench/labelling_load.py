"""Load test of the labelling API: N concurrent simulated annotators labelling frames the way the labelling page
does, against a real `dasip serve` subprocess, on SQLite and on PostgreSQL.

    .venv/bin/python bench/labelling_load.py [--annotators 50] [--frames 600] [--think 0,1,2]
                                             [--db sqlite,postgres] [--flow page,two-step]

Each annotator is a thread with its own HTTP connection and API token. Flow "page" (the default, what
static/js/label.js does): GET /api/projects/P, GET /api/projects/P/next once, then PUT /api/frames/{id}/vote?next=1
whose answer carries the next frame, until that is null. Flow "two-step" (two requests a vote): PUT vote, then
GET next.
`--think` seconds pass between a frame arriving and the vote (a person needs a second or more; 0 is a closed
loop, the worst case). Reports requests/s, votes/s, p50/p99 latency per request kind and of the wait from a vote
to the next frame, the server's CPU per request and per vote, the machine's load average, checks that every
frame ended with exactly k distinct annotators, and writes bench/out/labelling_load.json + .md. One uvicorn
worker; the server and the annotators share this machine. The concurrency test (tests/app/test_concurrency.py)
drives the same code.
"""

from __future__ import annotations

import argparse
import contextlib
import json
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
from collections.abc import Iterator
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

    def cpu_seconds(self) -> float:
        """User + system CPU time the server process has used so far (Linux /proc)."""
        fields = Path(f"/proc/{self.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@contextlib.contextmanager
def live_server(env: dict[str, str], port: int | None = None, timeout: float = 90.0) -> Iterator[Server]:
    """`dasip serve --no-worker --no-demo` in a subprocess; yields it (base URL, pid), stops it afterwards."""
    import httpx

    port = port or free_port()
    url = f"http://127.0.0.1:{port}"
    with tempfile.NamedTemporaryFile(prefix="dasip-serve-", suffix=".log") as log:
        proc = subprocess.Popen(
            [sys.executable, "-c", SERVE, "serve", "--host", "127.0.0.1", "--port", str(port), "--no-worker",
             "--no-demo"],
            env={**os.environ, **env}, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
        )
        try:
            deadline = time.monotonic() + timeout
            while True:
                if proc.poll() is not None:
                    tail = Path(log.name).read_text()[-2000:]
                    raise RuntimeError(f"dasip serve exited with {proc.returncode}: {tail}")
                try:
                    if httpx.get(f"{url}/api/auth/me", timeout=2).status_code == 401:
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError(f"dasip serve did not answer within {timeout} s")
                time.sleep(0.2)
            yield Server(url, proc.pid)
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@dataclass
class AnnotatorLog:
    name: str
    frames: list[int] = field(default_factory=list)  # in the order the queue handed them out
    votes: dict[int, str] = field(default_factory=dict)  # frame id -> label, for every 200 answer
    # project: GET the project (the page's first request); next: GET next; vote: PUT vote (with ?next=1 in the
    # page flow); wait: from sending a vote to holding the next frame (what the annotator waits for: one request
    # in the page flow, two in the two-step flow).
    latencies: dict[str, list[float]] = field(
        default_factory=lambda: {"project": [], "next": [], "vote": [], "wait": []}
    )
    errors: list[str] = field(default_factory=list)


FLOWS = ("page", "two-step")


def annotate(url: str, project: str, name: str, token: str, letters: str, seed: int, think: float,
             start: threading.Event, log: AnnotatorLog, max_votes: int | None = None, flow: str = "page") -> None:
    """One annotator until the queue is empty for them. flow "page" is what the labelling page does: GET next
    once (after GET project, as the page does), then PUT vote?next=1, whose answer carries the next frame.
    "two-step": GET next, then PUT vote and GET next for each frame."""
    import httpx

    rng = random.Random(seed)
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=60) as client:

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
                   seed: int = 0, max_votes: int | None = None, flow: str = "page") -> tuple[list[AnnotatorLog], float]:
    """All annotators at once (threads); returns their logs and the wall time."""
    start = threading.Event()
    logs = [AnnotatorLog(name) for name in tokens]
    threads = [
        threading.Thread(target=annotate, args=(url, project, log.name, tokens[log.name], letters, seed + i, think,
                                                start, log, max_votes, flow), daemon=True)
        for i, log in enumerate(logs)
    ]
    for t in threads:
        t.start()
    time.sleep(0.2)
    t0 = time.perf_counter()
    start.set()
    for t in threads:
        t.join()
    return logs, time.perf_counter() - t0


def write_store(path: Path, episodes: int, steps: int, size: int = 32) -> Path:
    """A synthetic episode store (distinct images, oracle phases)."""
    from policy.episodes import EpisodeWriter

    rng = np.random.default_rng(0)
    cut = np.linspace(0, steps, 5).astype(int)
    phase = np.zeros(steps, np.uint8)
    for code, (a, b) in zip([0, 1, 4, 5], zip(cut[:-1], cut[1:], strict=True), strict=True):
        phase[a:b] = code
    with EpisodeWriter(path, attrs={"env": "bench", "fps": 10, "phase_letters": "INGSCE"}) as w:
        for e in range(episodes):
            img = rng.integers(0, 255, size=(steps, size, size, 3), dtype=np.uint8)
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


def bench_one(kind: str, annotators: int, frames: int, think: float, k: int = 3, flow: str = "page") -> dict:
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
            env = {"DASIP_DATA_DIR": str(settings.data_dir), "DASIP_DATABASE_URL": url, "DASIP_DEMO": "0",
                   "DASIP_ADMIN_PASSWORD": "bench-admin-pw"}
            with live_server(env) as server:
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
            "db": kind, "flow": flow, "annotators": annotators, "frames": episodes * steps, "k": k, "think_s": think,
            "wall_s": round(wall, 2), "requests": n_requests, "requests_per_s": round(n_requests / wall, 1),
            "votes_per_s": round(n_votes / wall, 1), "next": percentiles(lat["next"]), "vote": percentiles(lat["vote"]),
            "wait": percentiles(lat["wait"]), "project": percentiles(lat["project"]),
            "all": percentiles(lat["project"] + lat["next"] + lat["vote"]),
            "server_cpu_ms_per_request": round(1000 * cpu / max(1, n_requests), 2),
            "server_cpu_ms_per_vote": round(1000 * cpu / max(1, n_votes), 2),
            "load_average_before": load_before, "load_average_after": load_after, "check": result,
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--annotators", type=int, default=50)
    ap.add_argument("--frames", type=int, default=600, help="frames in the project (each needs k=3 votes)")
    ap.add_argument("--think", type=str, default="0,1,2", help="comma-separated think times in seconds")
    ap.add_argument("--db", default="sqlite,postgres")
    ap.add_argument("--flow", default="page", help="comma-separated: page (vote?next=1, what the labelling page "
                    "does) and/or two-step (vote, then GET next: the flow before ?next=1)")
    args = ap.parse_args()
    flows = args.flow.split(",")
    for flow in flows:
        if flow not in FLOWS:
            ap.error(f"--flow: {flow!r} is not one of {', '.join(FLOWS)}")
    rows = []
    for kind in args.db.split(","):
        for think in (float(x) for x in args.think.split(",")):
            for flow in flows:
                print(f"{kind}: {args.annotators} annotators, think {think} s, flow {flow} ...", flush=True)
                rows.append(bench_one(kind, args.annotators, args.frames, think, flow=flow))
    out = ROOT / "bench" / "out"
    out.mkdir(parents=True, exist_ok=True)
    tmp_json = out / "labelling_load.json.tmp"
    tmp_json.write_text(json.dumps(rows, indent=2))
    tmp_json.replace(out / "labelling_load.json")
    lines = [
        f"Labelling load: {args.annotators} concurrent annotators (threads), against `dasip serve` (1 uvicorn "
        f"worker), k=3, on this machine ({os.cpu_count()} cores, shared). wait = from sending a vote to holding the "
        "next frame; load = the 1-minute load average before/after the run.",
        "",
        "| DB | flow | think s | votes | wall s | req/s | votes/s | wait p50/p99 ms | project p50/p99 ms "
        "| next p50/p99 ms | vote p50/p99 ms | all req p50/p99 ms | server CPU ms/req | ms/vote | load | exactly-k "
        "| lost | errors |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    def pp(stats: dict) -> str:
        return f"{stats['p50_ms']}/{stats['p99_ms']}" if stats["n"] else "–"

    for r in rows:
        c = r["check"]
        lines.append(
            f"| {r['db']} | {r['flow']} | {r['think_s']} | {c['votes_stored']} | {r['wall_s']} | {r['requests_per_s']} "
            f"| {r['votes_per_s']} | {pp(r['wait'])} | {pp(r['project'])} | {pp(r['next'])} | {pp(r['vote'])} "
            f"| {pp(r['all'])} "
            f"| {r['server_cpu_ms_per_request']} | {r['server_cpu_ms_per_vote']} "
            f"| {r['load_average_before'][0]}/{r['load_average_after'][0]} "
            f"| {'yes' if c['frames_not_exactly_k'] == 0 else 'NO'} | {c['lost']} | {c['errors']} |"
        )
    table = "\n".join(lines) + "\n"
    tmp_md = out / "labelling_load.md.tmp"
    tmp_md.write_text(table)
    tmp_md.replace(out / "labelling_load.md")
    print(table)


if __name__ == "__main__":
    main()
