"""Simulated annotators: votes from the frames' oracle phases with realistic confusion, cast through the same
queue and vote services as people (so exactly-k and consensus hold), by accounts marked `is_simulated`.

Confusion model: each simulated user has an accuracy drawn around `accuracy` (sd 0.03). A wrong answer is a
neighbouring phase of the same episode (the phase just before or after in the oracle sequence), and frames next
to a phase boundary are about twice as often wrong as frames inside a phase. One wrong answer in six is
"unsure" instead. `confusion="near-grab"` adds the paper's most common boundary case: Near and Grabbing are
mistaken for each other about twice as often, and mostly for each other.
"""

from __future__ import annotations

import random
from collections import Counter
from dataclasses import dataclass
from typing import Any

from sqlmodel import select

from app.core.db import Database
from app.models import UNSURE, Frame, Role, User
from app.services import queue, votes
from app.services.errors import Conflict, Invalid
from app.services.labels import letters
from app.services.projects import get_project
from app.services.users import create_user

CONFUSIONS = ("neighbour", "near-grab")
BOUNDARY_FACTOR = 1.8
INSIDE_FACTOR = 0.8
UNSURE_SHARE = 1 / 6


@dataclass
class SimulatedUser:
    id: int
    name: str
    accuracy: float
    rng: random.Random


def simulated_users(db: Database, n: int, accuracy: float, seed: int) -> list[SimulatedUser]:
    """sim-01 .. sim-NN, created when missing (they can never log in)."""
    rng = random.Random(seed)
    out = []
    with db.read() as session:
        existing = {u.name: u for u in session.exec(select(User).where(User.name.like("sim-%"))).all()}
    for i in range(1, n + 1):
        name = f"sim-{i:02d}"
        user = existing.get(name)
        if user is None:
            user = create_user(db, name, Role.annotator, None, simulated=True)
        elif not user.is_simulated:
            raise Conflict(f"user {name!r} exists and is not a simulated user")
        acc = min(0.99, max(0.3, rng.gauss(accuracy, 0.03)))
        out.append(SimulatedUser(user.id, name, acc, random.Random(rng.getrandbits(64))))
    return out


def _context(db: Database, project_id: int) -> dict[int, dict[str, Any]]:
    """For each frame: its phase, the neighbouring phases in its episode, whether it sits at a boundary."""
    with db.read() as session:
        rows = session.exec(
            select(Frame.id, Frame.episode_id, Frame.index, Frame.phase)
            .where(Frame.project_id == project_id)
            .order_by(Frame.episode_id, Frame.index)
        ).all()
    by_episode: dict[int, list[tuple[int, str | None]]] = {}
    for fid, eid, _idx, phase in rows:
        by_episode.setdefault(eid, []).append((fid, phase))
    ctx: dict[int, dict[str, Any]] = {}
    for frames in by_episode.values():
        runs: list[str] = []
        for _fid, phase in frames:
            if phase is not None and (not runs or runs[-1] != phase):
                runs.append(phase)
        for i, (fid, phase) in enumerate(frames):
            if phase is None:
                ctx[fid] = {"phase": None}
                continue
            near = {p for _f, p in frames[max(0, i - 1) : i + 2] if p is not None and p != phase}
            adjacent = set()
            for j, p in enumerate(runs):
                if p == phase:
                    adjacent |= {runs[j - 1]} if j > 0 else set()
                    adjacent |= {runs[j + 1]} if j + 1 < len(runs) else set()
            ctx[fid] = {"phase": phase, "boundary": bool(near), "near": sorted(near), "adjacent": sorted(adjacent)}
    return ctx


def answer(user: SimulatedUser, info: dict[str, Any], label_set: list[str], confusion: str) -> str:
    phase = info["phase"]
    p_err = (1 - user.accuracy) * (BOUNDARY_FACTOR if info["boundary"] else INSIDE_FACTOR)
    near_grab = confusion == "near-grab" and phase in ("N", "G") and {"N", "G"} <= set(label_set)
    if near_grab:
        p_err *= 2
    if user.rng.random() >= min(p_err, 0.9):
        return phase
    if user.rng.random() < UNSURE_SHARE:
        return UNSURE
    if near_grab and user.rng.random() < 0.75:
        return "G" if phase == "N" else "N"
    options = info["near"] or info["adjacent"] or [x for x in label_set if x != phase]
    return user.rng.choice(options)


def simulate_annotators(
    db: Database,
    project_name: str,
    *,
    users: int = 8,
    accuracy: float = 0.85,
    confusion: str = "neighbour",
    seed: int = 0,
    max_votes: int | None = None,
) -> dict[str, Any]:
    """Let `users` simulated annotators label the project until the queue is empty for all of them."""
    if confusion not in CONFUSIONS:
        raise Invalid(f"confusion: {confusion!r} is not one of {', '.join(CONFUSIONS)}")
    if not 1 <= users <= 99:
        raise Invalid(f"users: must be from 1 to 99, not {users}")
    if not 0.0 < accuracy <= 1.0:
        raise Invalid(f"accuracy: must be in (0, 1], not {accuracy}")
    with db.read() as session:
        project = get_project(session, project_name)
    label_set = letters(project)
    ctx = _context(db, project.id)
    sims = simulated_users(db, users, accuracy, seed)
    order_rng = random.Random(seed + 1)
    active = list(sims)
    cast: Counter = Counter()
    skipped = 0
    total = 0
    while active and (max_votes is None or total < max_votes):
        order_rng.shuffle(active)
        for user in list(active):
            frame = queue.next_frame(db, user.id, project.name)
            if frame is None:
                active.remove(user)
                continue
            info = ctx.get(frame["id"]) or {"phase": None}
            if info["phase"] is None or info["phase"] not in label_set:
                votes.skip_frame(db, user.id, frame["id"])  # nothing to simulate from: leave it to people
                skipped += 1
                continue
            label = answer(user, info, label_set, confusion)
            votes.cast_vote(db, user.id, frame["id"], label)
            cast[label] += 1
            total += 1
            if max_votes is not None and total >= max_votes:
                break
    return {
        "project": project.name,
        "users": [{"name": u.name, "accuracy": round(u.accuracy, 3)} for u in sims],
        "votes": total,
        "by_label": dict(sorted(cast.items())),
        "skipped_without_phase": skipped,
    }
