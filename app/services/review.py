"""Frames waiting for a researcher: ties, too many "unsure" votes, no majority / below the plurality's minimum
share (the project's consensus rule), and stuck frames (open frames that cannot get their k votes any more:
app.services.stuck)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func
from sqlmodel import select

from app.core.db import Database
from app.models import Consensus, ConsensusStatus, Episode, Frame, User, Vote
from app.services.consensus import review_reason
from app.services.projects import get_project
from app.services.queue import image_url
from app.services.stuck import find_stuck


def review_queue(db: Database, project_name: str, limit: int = 200) -> dict[str, Any]:
    with db.read() as session:
        project = get_project(session, project_name)
        total = session.exec(
            select(func.count()).select_from(Consensus).where(
                Consensus.project_id == project.id, Consensus.status == ConsensusStatus.review.value
            )
        ).one()
        rows = session.exec(
            select(Frame, Consensus, Episode)
            .join(Consensus, Consensus.frame_id == Frame.id)
            .join(Episode, Episode.id == Frame.episode_id)
            .where(Consensus.project_id == project.id, Consensus.status == ConsensusStatus.review.value)
            .order_by(Frame.seq)
            .limit(limit)
        ).all()
        ids = [f.id for f, _, _ in rows]
        votes: dict[int, list[dict]] = {}
        if ids:
            for v, u in session.exec(
                select(Vote, User).join(User, User.id == Vote.user_id).where(Vote.frame_id.in_(ids)).order_by(Vote.slot)
            ).all():
                votes.setdefault(v.frame_id, []).append({"user": u.name, "simulated": u.is_simulated, "label": v.label})
        stuck = find_stuck(session, project, limit=limit)
    frames = []
    for frame, cons, episode in rows:
        reason = review_reason(cons.counts, cons.n_unsure, project.k, project.consensus_rule, project.min_share,
                               cons.review_decision == "rejected")
        frames.append(
            {"id": frame.id, "image_url": image_url(frame.id), "episode": episode.name, "episode_id": episode.id,
             "index": frame.index, "counts": cons.counts, "unsure": cons.n_unsure, "reason": reason,
             "votes": votes.get(frame.id, [])}
        )
    for item in stuck["frames"]:
        frames.append({**item, "reason": "stuck", "counts": {}, "unsure": 0, "votes": []})
    return {"project": project.name, "total": total + stuck["total"], "in_review": total, "stuck": stuck["total"],
            "frames": frames}
