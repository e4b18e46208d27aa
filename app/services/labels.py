"""A project's label set as the voting code reads it: its letters, and a vote's label checked against them.

Apart from app.services.projects so that the vote path (app.services.votes) needs nothing from the project
service, which in turn uses the votes' consensus code when k changes.
"""

from __future__ import annotations

from app.models import UNSURE, Project
from app.services.errors import Forbidden, Invalid


def letters(project: Project) -> list[str]:
    return [item["letter"] for item in project.labels]


def check_may_label(project: Project, user_id: int) -> None:
    """403 unless the project lets this account label (`labellers` None: everyone). No query: the list is on
    the project row the caller already holds."""
    if project.labellers is not None and user_id not in project.labellers:
        raise Forbidden(f"you are not one of the annotators of project {project.name!r} (an admin sets who may label)")


def check_label(project: Project, label: str) -> str:
    """A vote's label: one of the project's letters (any case) or "unsure"."""
    value = (label or "").strip()
    if value.lower() == UNSURE:
        return UNSURE
    if value.upper() in letters(project):
        return value.upper()
    raise Invalid(f"label: {label!r} is not one of {', '.join(letters(project))} or {UNSURE!r}")
