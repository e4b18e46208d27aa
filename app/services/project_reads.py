"""Read-only project rows for the labelling hot path (next, vote).

`next` and `vote` read their project on every request (k, letters, consensus rule, who may label) and never
change it. Loading it through the ORM costs several times what the query does; these functions run one
prepared statement and build a `Project` outside the session: changes made to it are never saved (use
app.services.projects.get_project for that).
"""

from __future__ import annotations

import re

from sqlalchemy import bindparam, select
from sqlmodel import Session

from app.core.prepared import Prepared
from app.models import Project
from app.services.errors import NotFound

PROJECT_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
_cols = Project.__table__.c
_KEYS = [c.key for c in _cols]
_BY_NAME = Prepared(select(*_cols).where(_cols.name == bindparam("name")))
_BY_ID = Prepared(select(*_cols).where(_cols.id == bindparam("id")))


def _build(row: tuple) -> Project:
    return Project.model_construct(**dict(zip(_KEYS, row, strict=True)))


def read_project(session: Session, name: str) -> Project:
    """The project of that name (404 when there is none, or the name is malformed, e.g. "../x")."""
    row = _BY_NAME.run(session, {"name": name}).first() if PROJECT_NAME_RE.match(name or "") else None
    if row is None:
        raise NotFound(f"no project named {name!r}")
    return _build(row)


def read_project_by_id(session: Session, project_id: int) -> Project:
    row = _BY_ID.run(session, {"id": project_id}).first()
    if row is None:
        raise NotFound(f"no project with id {project_id}")
    return _build(row)
