"""app.core.prepared: statements run on the driver's cursor give what SQLAlchemy's own execution gives, on SQLite
and PostgreSQL (types converted both ways, expanding lists, literal binds), and fail the same way."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import bindparam, select
from sqlalchemy.exc import IntegrityError

from app.core.db import Database
from app.core.prepared import Prepared
from app.models import Consensus, Frame, Lease, Project, utcnow
from app.services.project_reads import read_project, read_project_by_id
from app.services.projects import get_project

_frame = Frame.__table__
_cons = Consensus.__table__
_lease = Lease.__table__
_FRAMES_IN = Prepared(select(_frame.c.id, _frame.c.index).where(_frame.c.id.in_(bindparam("ids", expanding=True)))
                      .order_by(_frame.c.id))
_CONSENSUS = Prepared(select(_cons.c.frame_id, _cons.c.counts, _cons.c.updated_at, _cons.c.status)
                      .where(_cons.c.project_id == bindparam("p")).order_by(_cons.c.frame_id))
_FIRST_FRAME = Prepared(select(_frame.c.id).where(_frame.c.project_id == bindparam("p")).order_by(_frame.c.id).limit(1))
_INSERT_LEASE = Prepared(_lease.insert())
_LEASES = Prepared(select(_lease.c.frame_id, _lease.c.expires_at).order_by(_lease.c.frame_id))


def _project_id(db: Database, name: str) -> int:
    with db.read() as session:
        return get_project(session, name).id


def test_rows_and_types_match_sqlalchemy(db: Database, toy_project: str) -> None:
    pid = _project_id(db, toy_project)
    with db.read() as session:
        ours = _CONSENSUS.run(session, {"p": pid}).all()
        theirs = [tuple(r) for r in session.connection().execute(_CONSENSUS.stmt, {"p": pid}).all()]
        ids = [r[0] for r in ours]
        # every list length gets its own text; the same statement serves 1, 3 and 5 ids
        for n in (1, 3, 5, 1):
            got = _FRAMES_IN.run(session, {"ids": ids[:n]}).all()
            assert [r[0] for r in got] == ids[:n]
        assert _FIRST_FRAME.run(session, {"p": pid}).scalar() == ids[0]  # LIMIT 1: a literal bind
    assert ours == theirs and len(ours) == 18
    assert isinstance(ours[0][1], dict)  # JSON decoded
    assert ours[0][2].tzinfo is not None  # an aware datetime, as the ORM gives


def test_writes_convert_values_and_share_the_transaction(db: Database, toy_project: str) -> None:
    from app.services import users

    pid = _project_id(db, toy_project)
    uid = users.create_user(db, "ann", "annotator", None).id
    until = utcnow() + dt.timedelta(seconds=60)
    lease = {"frame_id": None, "slot": 0, "user_id": uid, "project_id": pid, "expires_at": until}
    with db.read() as session:
        lease["frame_id"] = session.execute(select(_frame.c.id).where(_frame.c.project_id == pid).limit(1)).scalar()
    # a failure later in the transaction takes the prepared write with it
    with pytest.raises(RuntimeError), db.write() as session:
        _INSERT_LEASE.run(session, lease)
        raise RuntimeError("roll back")
    with db.read() as session:
        assert _LEASES.run(session).all() == []
    with db.write() as session:
        _INSERT_LEASE.run(session, lease)
    with db.read() as session:
        assert _LEASES.run(session).all() == [(lease["frame_id"], until)]  # the aware datetime back, as stored
        # the driver's errors arrive as SQLAlchemy's, so Database.run_write retries a lost race as before
        with pytest.raises(IntegrityError):
            _INSERT_LEASE.run(session, lease)


def test_misuse_is_refused(db: Database, toy_project: str) -> None:
    with db.read() as session:
        with pytest.raises(ValueError, match="non-empty"):
            _FRAMES_IN.run(session, {"ids": []})
        with pytest.raises(KeyError, match="'p'"):
            _FIRST_FRAME.run(session, {})
        # an INSERT without a column that has a Python-side default: SQLAlchemy would fill it in, we refuse
        with pytest.raises(ValueError, match="missing: mode"):
            Prepared(Frame.metadata.tables["vote"].insert()).run(session, {"frame_id": 1, "slot": 0, "user_id": 1,
                                                                            "label": "I", "created_at": utcnow(),
                                                                            "updated_at": utcnow()})


def test_read_project_matches_the_orm_row(db: Database, toy_project: str) -> None:
    with db.read() as session:
        orm = get_project(session, toy_project)
        by_name = read_project(session, toy_project)
        by_id = read_project_by_id(session, orm.id)
    fields = Project.model_fields
    assert {f: getattr(by_name, f) for f in fields} == {f: getattr(orm, f) for f in fields}
    assert {f: getattr(by_id, f) for f in fields} == {f: getattr(orm, f) for f in fields}
