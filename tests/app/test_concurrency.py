"""Exactly-k under races: 50 annotators against a LIVE `dasip serve` (uvicorn subprocess on a free port), on
SQLite and PostgreSQL. No vote lost or duplicated, every frame ends with exactly k distinct annotators, and the
stored consensus equals a recomputation from the votes table."""

from __future__ import annotations

import importlib.util
import sys
import threading
from pathlib import Path

import httpx

from app.core.db import get_database

_spec = importlib.util.spec_from_file_location(
    "labelling_load", Path(__file__).resolve().parents[2] / "bench" / "labelling_load.py"
)
load = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = load  # its dataclasses look their module up while being made
_spec.loader.exec_module(load)

ANNOTATORS = 50


def _env(settings) -> dict[str, str]:  # type: ignore[no-untyped-def]
    return {"DASIP_DATA_DIR": str(settings.data_dir), "DASIP_DATABASE_URL": settings.database_url, "DASIP_DEMO": "0",
            "DASIP_ADMIN_PASSWORD": "admin-password-for-tests"}


def _burst(url: str, tokens: dict[str, str], frame_id: int) -> list:  # type: ignore[type-arg]
    """Everyone PUTs a vote on the same frame at the same moment (no queue, no lease)."""
    start = threading.Event()
    logs = {name: load.AnnotatorLog(name) for name in tokens}
    codes: dict[str, int] = {}

    def put(name: str) -> None:
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {tokens[name]}"}, timeout=60) as c:
            start.wait()
            codes[name] = c.put(f"/api/frames/{frame_id}/vote", json={"label": "N"}).status_code
            if codes[name] == 200:
                logs[name].votes[frame_id] = "N"

    threads = [threading.Thread(target=put, args=(name,)) for name in tokens]
    for t in threads:
        t.start()
    start.set()
    for t in threads:
        t.join()
    assert sorted(codes.values()).count(200) == 3 and sorted(codes.values()).count(409) == ANNOTATORS - 3, codes
    return list(logs.values())


def test_fifty_annotators_exactly_k_live(settings, tmp_path) -> None:
    from sqlmodel import select

    from app.models import Consensus, Frame, Vote

    store = load.write_store(tmp_path / "store", episodes=1, steps=40)
    tokens = load.prepare(settings, store, "race", ANNOTATORS, every=1, k=3)
    db = get_database(settings)
    with load.live_server(_env(settings)) as server:
        burst_logs = _burst(server.url, tokens, frame_id=1)
        logs, _wall = load.run_annotators(server.url, "race", tokens, think=0.0, seed=1)
        # Everyone was told "nothing left" at the end.
        r = httpx.get(f"{server.url}/api/projects/race/next", headers={"Authorization": f"Bearer {tokens['load-000']}"})
        assert r.status_code == 204
    merged = {log.name: load.AnnotatorLog(log.name) for log in logs}
    for log in logs + burst_logs:
        merged[log.name].votes.update(log.votes)
        merged[log.name].frames += log.frames
        merged[log.name].errors += log.errors
    result = load.check(db, "race", list(merged.values()), k=3)
    assert result == {
        "frames": 40, "votes_stored": 120, "votes_acknowledged": 120, "lost": 0, "unacknowledged": 0,
        "frames_not_exactly_k": 0, "counter_mismatches": 0, "consensus_mismatches": 0, "repeat_frames": 0,
        "errors": 0,
    }, result
    assert sum(1 for log in logs if log.votes) > 10  # the queue really spread the work over many annotators
    with db.read() as s:
        assert sorted(s.exec(select(Vote.slot).where(Vote.frame_id == 1)).all()) == [0, 1, 2]
        cons = s.get(Consensus, 1)
        assert s.get(Frame, 1).n_votes == 3 and (cons.status, cons.method, cons.label) == ("resolved", "unanimous", "N")
