"""Episodes of a project and the timeline view of one episode."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func
from sqlmodel import select

from app.core.db import Database
from app.models import Episode, Frame, Project, Vote
from app.services.errors import NotFound
from app.services.projects import get_project
from app.services.queue import image_url
from app.services.votes import effective_k


def list_episodes(db: Database, project_name: str, user_id: int) -> list[dict[str, Any]]:
    with db.read() as session:
        project = get_project(session, project_name)
        rows = session.exec(
            select(
                Episode,
                func.count(Frame.id),
                func.coalesce(func.sum(Frame.n_votes), 0),
                func.coalesce(func.sum(project.k - Frame.k_override), 0),
            )
            .join(Frame, Frame.episode_id == Episode.id, isouter=True)
            .where(Episode.project_id == project.id)
            .group_by(Episode.id)
            .order_by(Episode.position)
        ).all()
        mine = dict(
            session.exec(
                select(Frame.episode_id, func.count())
                .join(Vote, Vote.frame_id == Frame.id)
                .where(Frame.project_id == project.id, Vote.user_id == user_id)
                .group_by(Frame.episode_id)
            ).all()
        )
    return [
        {
            "id": ep.id, "name": ep.name, "position": ep.position, "length": ep.length, "env": ep.env,
            "success": ep.success, "frames": n_frames, "votes": int(n_votes),
            "votes_needed": n_frames * project.k - int(lowered),
            "my_votes": mine.get(ep.id, 0),
        }
        for ep, n_frames, n_votes, lowered in rows
    ]


def episode_detail(db: Database, episode_id: int, user_id: int) -> dict[str, Any]:
    with db.read() as session:
        episode = session.get(Episode, episode_id)
        if episode is None:
            raise NotFound(f"no episode with id {episode_id}")
        project = session.get(Project, episode.project_id)
        frames = session.exec(select(Frame).where(Frame.episode_id == episode.id).order_by(Frame.index)).all()
        mine = dict(
            session.exec(
                select(Vote.frame_id, Vote.label)
                .join(Frame, Frame.id == Vote.frame_id)
                .where(Frame.episode_id == episode.id, Vote.user_id == user_id)
            ).all()
        )
        neighbours = session.exec(
            select(Episode.id, Episode.position)
            .where(Episode.project_id == project.id, Episode.position.in_([episode.position - 1, episode.position + 1]))
        ).all()
    by_pos = {pos: eid for eid, pos in neighbours}
    return {
        "id": episode.id,
        "project": project.name,
        "name": episode.name,
        "position": episode.position,
        "length": episode.length,
        "k": project.k,  # each frame's own k is in its row (lower where a researcher lowered it)
        "previous_id": by_pos.get(episode.position - 1),
        "next_id": by_pos.get(episode.position + 1),
        "frames": [
            {"id": f.id, "index": f.index, "image_url": image_url(f.id), "n_votes": f.n_votes,
             "k": effective_k(project.k, f.k_override),
             "full": f.n_votes >= effective_k(project.k, f.k_override), "my_vote": mine.get(f.id)}
            for f in frames
        ],
    }
