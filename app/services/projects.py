"""Projects: a name (the URL id), a label set and an overlap k."""

from __future__ import annotations

import re
from typing import Any

from sqlalchemy import bindparam, delete, func, update
from sqlmodel import Session, select

from app.core.db import Database
from app.models import Consensus, ConsensusStatus, Episode, Frame, FrameSlot, Lease, Project, Vote
from app.services.errors import Conflict, Invalid, NotFound
from app.services.labels import letters
from app.services.votes import effective_k, recompute_consensus_in

PROJECT_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
MAX_K = 16

# The paper's six difficulty categories, with the descriptions of its appendix "Difficulty Categories".
DEFAULT_LABELS: list[dict[str, str]] = [
    {
        "letter": "I",
        "name": "Initial",
        "description": "The robot is positioned away from targets and objects, performing gross positioning "
        "movements in free space. No precise control is needed.",
    },
    {
        "letter": "N",
        "name": "Near",
        "description": "The robot is approaching within approximately 10cm of a target object but has not yet "
        "initiated contact or grasping. Some care in motion planning is required.",
    },
    {
        "letter": "G",
        "name": "Grabbing",
        "description": "The robot is in the process of grasping an object, or has grasped an object and is moving "
        "it to a new location. Moderate precision is required.",
    },
    {
        "letter": "S",
        "name": "Stochastic",
        "description": "The robot is attempting a precise placement or alignment task that requires controlled "
        "variability (e.g., inserting a tool, threading a needle). High precision with some exploration is "
        "needed.",
    },
    {
        "letter": "C",
        "name": "Continuous",
        "description": "The robot is pushing or manipulating an object without grasping, requiring continuous fine "
        "control with millimeter precision (e.g., pushing a block along a specific path).",
    },
    {
        "letter": "E",
        "name": "End",
        "description": "Task objectives have been achieved, and the robot is in a terminal state or moving away "
        "from completed objectives.",
    },
]


def check_project_name(name: str) -> str:
    if not PROJECT_NAME_RE.match(name or ""):
        raise Invalid(
            f"project: {name!r} must be 1-64 lower-case letters, digits, '_' or '-', starting with a letter or digit"
        )
    return name


def check_labels(labels: list[dict[str, Any]]) -> list[dict[str, str]]:
    """Letters: one upper-case letter or digit each, unique, never "unsure"."""
    if not labels:
        raise Invalid("labels: a project needs at least one label")
    seen: set[str] = set()
    out = []
    for i, item in enumerate(labels):
        letter = str(item.get("letter", "")).strip()
        if not re.fullmatch(r"[A-Z0-9]", letter):
            raise Invalid(f"labels[{i}].letter: {letter!r} must be one upper-case letter or digit")
        if letter in seen:
            raise Invalid(f"labels[{i}].letter: {letter!r} appears twice")
        seen.add(letter)
        out.append(
            {
                "letter": letter,
                "name": str(item.get("name") or letter)[:64],
                "description": str(item.get("description") or "")[:2000],
            }
        )
    return out


def check_k(k: int) -> int:
    if not isinstance(k, int) or not 1 <= k <= MAX_K:
        raise Invalid(f"k: must be a whole number from 1 to {MAX_K}, not {k!r}")
    return k


_BY_NAME = select(Project).where(Project.name == bindparam("name"))


def get_project(session: Session, name: str) -> Project:
    # Only a well-formed name reaches the query; anything else (e.g. "../x") is simply unknown.
    project = session.exec(_BY_NAME, params={"name": name}).first() if PROJECT_NAME_RE.match(name or "") else None
    if project is None:
        raise NotFound(f"no project named {name!r}")
    return project


def create_project(
    db: Database,
    name: str,
    *,
    title: str = "",
    description: str = "",
    labels: list[dict[str, Any]] | None = None,
    k: int = 3,
    created_by: int | None = None,
    exist_ok: bool = False,
) -> Project:
    check_project_name(name)
    label_set = check_labels(labels) if labels is not None else [dict(x) for x in DEFAULT_LABELS]
    check_k(k)

    def tx(session: Session) -> Project:
        existing = session.exec(select(Project).where(Project.name == name)).first()
        if existing is not None:
            if exist_ok:
                return existing
            raise Conflict(f"a project named {name!r} exists already")
        project = Project(
            name=name, title=title or name, description=description, labels=label_set, k=k, created_by=created_by
        )
        session.add(project)
        session.flush()
        return project

    return db.run_write(tx)


def update_project(
    db: Database,
    name: str,
    *,
    title: str | None = None,
    description: str | None = None,
    labels: list[dict[str, Any]] | None = None,
    k: int | None = None,
) -> Project:
    """Change a project. Letters that votes already use cannot be removed; k adds or frees vote slots and every
    frame's consensus is recomputed for it, in the same transaction (k and the consensus never disagree)."""
    new_labels = check_labels(labels) if labels is not None else None
    if k is not None:
        check_k(k)

    def tx(session: Session) -> Project:
        project = get_project(session, name)
        if title is not None:
            project.title = title[:200]
        if description is not None:
            project.description = description
        if new_labels is not None:
            removed = set(letters(project)) - {x["letter"] for x in new_labels}
            if removed:
                used = session.exec(
                    select(Vote.label)
                    .join(Frame, Frame.id == Vote.frame_id)
                    .where(Frame.project_id == project.id, Vote.label.in_(sorted(removed)))
                    .limit(1)
                ).first()
                if used is not None:
                    raise Conflict(f"labels: votes use {used!r}, so it cannot be removed")
            project.labels = new_labels
        if k is not None and k != project.k:
            _resize_slots(session, project, k)
            project.k = k
        session.add(project)
        if k is not None:
            recompute_consensus_in(session, project)
        return project

    return db.run_write(tx)


def _resize_slots(session: Session, project: Project, k: int) -> None:
    """Every frame's slot rows follow its own k: the project's, or the lower one a researcher set for it."""
    if k > project.k:
        rows = session.exec(select(Frame.id, Frame.k_override).where(Frame.project_id == project.id)).all()
        for fid, own in rows:
            for slot in range(effective_k(project.k, own), effective_k(k, own)):
                session.add(FrameSlot(frame_id=fid, slot=slot))
        return
    busy = session.exec(
        select(Vote.frame_id)
        .join(Frame, Frame.id == Vote.frame_id)
        .where(Frame.project_id == project.id, Vote.slot >= k)
        .limit(1)
    ).first()
    if busy is not None:
        raise Conflict(f"k: frame {busy} already has more than {k} votes")
    session.execute(delete(Lease).where(Lease.project_id == project.id, Lease.slot >= k))
    session.execute(
        delete(FrameSlot).where(
            FrameSlot.slot >= k, FrameSlot.frame_id.in_(select(Frame.id).where(Frame.project_id == project.id))
        )
    )
    # a frame's own k at or above the new project k lowers nothing any more
    session.execute(
        update(Frame).where(Frame.project_id == project.id, Frame.k_override >= k).values(k_override=None)
    )


def list_projects(db: Database) -> list[Project]:
    with db.read() as session:
        return list(session.exec(select(Project).order_by(Project.name)).all())


def project_counts(session: Session, project: Project) -> dict[str, int]:
    frames = session.exec(select(func.count()).select_from(Frame).where(Frame.project_id == project.id)).one()
    episodes = session.exec(select(func.count()).select_from(Episode).where(Episode.project_id == project.id)).one()
    votes, lowered = session.exec(
        select(func.coalesce(func.sum(Frame.n_votes), 0),
               func.coalesce(func.sum(project.k - Frame.k_override), 0)).where(Frame.project_id == project.id)
    ).one()
    by_status = dict(
        session.exec(
            select(Consensus.status, func.count())
            .where(Consensus.project_id == project.id)
            .group_by(Consensus.status)
        ).all()
    )
    return {
        "episodes": episodes,
        "frames": frames,
        "votes": int(votes),
        "votes_needed": frames * project.k - int(lowered),  # frames with a lowered k need fewer
        "resolved": by_status.get(ConsensusStatus.resolved.value, 0),
        "review": by_status.get(ConsensusStatus.review.value, 0),
        "open": by_status.get(ConsensusStatus.open.value, 0),
    }


def project_dict(project: Project, counts: dict[str, int] | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {
        "name": project.name,
        "title": project.title,
        "description": project.description,
        "labels": project.labels,
        "k": project.k,
        "created_at": project.created_at.isoformat(),
    }
    if counts is not None:
        out["counts"] = counts
    return out
