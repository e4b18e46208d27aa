"""First run: migrate, the admin account once, the Push-T demo project on a new data dir."""

from __future__ import annotations

import dataclasses
import io

import pytest
from sqlmodel import select

from app.bootstrap import MARKER, bootstrap
from app.core import security
from app.models import Frame, Project, User


def test_admin_from_environment_once(settings, db) -> None:
    out = io.StringIO()
    report = bootstrap(dataclasses.replace(settings, admin_password="from-the-env-1"), demo=False, out=out)
    assert report.admin_created and report.admin_password is None
    assert "DASIP_ADMIN_PASSWORD" in out.getvalue() and "from-the-env-1" not in out.getvalue()
    with db.read() as s:
        admin = s.exec(select(User).where(User.name == "admin")).one()
    assert admin.role == "admin" and security.verify_password("from-the-env-1", admin.password_hash)
    again = bootstrap(settings, demo=False, out=io.StringIO())
    assert not again.admin_created
    assert (settings.data_dir / MARKER).exists()


def test_generated_password_printed_once(settings, db) -> None:
    out = io.StringIO()
    report = bootstrap(settings, demo=False, out=out)
    assert report.admin_password and report.admin_password in out.getvalue()
    with db.read() as s:
        admin = s.exec(select(User).where(User.name == "admin")).one()
    assert security.verify_password(report.admin_password, admin.password_hash)
    out2 = io.StringIO()
    bootstrap(settings, demo=False, out=out2)
    assert report.admin_password not in out2.getvalue()


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)  # recording does not depend on the database
def test_demo_project_on_a_new_data_dir(settings, db) -> None:
    out = io.StringIO()
    report = bootstrap(settings, demo=True, out=out)
    assert report.demo and report.demo.startswith("demo project"), report.demo
    with db.read() as s:
        project = s.exec(select(Project).where(Project.name == "demo")).one()
        frames = s.exec(select(Frame).where(Frame.project_id == project.id)).all()
    assert len(frames) > 40 and all(f.phase in set("INGSCE") for f in frames)
    assert {f.width for f in frames} == {256}
    # the committed CNN artifacts are in the registry, so the Rollouts page has classifiers from the start
    from app.services.artifacts import list_artifacts

    names = sorted(a["name"].split()[0] for a in list_artifacts(db))
    assert names == ["lift_cnn", "pusht_cnn"] and "Registered the committed classifier artifacts" in out.getvalue()
    # Not a new data dir any more: no second demo.
    assert bootstrap(settings, demo=True, out=io.StringIO()).demo is None
