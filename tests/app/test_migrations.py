"""The migrations produce exactly the models' schema, on SQLite and PostgreSQL."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, text
from sqlmodel import select

import app.models as models
from app.core.db import get_database, migrate


def test_migrations_match_models(settings) -> None:
    migrate(settings)  # idempotent: the copy is migrated already
    db = get_database(settings)
    with db.engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True, "compare_server_default": False})
        assert compare_metadata(ctx, models.metadata) == []
        tables = set(inspect(conn).get_table_names())
    assert {t.name for t in models.metadata.sorted_tables} <= tables
    assert "alembic_version" in tables


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_sqlite_connection_settings(settings) -> None:
    db = get_database(settings)
    with db.engine.connect() as conn:
        assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
        assert conn.execute(text("PRAGMA busy_timeout")).scalar() >= 5000


def _alembic(settings, command_name: str, revision: str) -> None:  # type: ignore[no-untyped-def]
    from alembic import command

    from app.core.db import alembic_config

    db = get_database(settings)
    with db.engine.begin() as conn:
        cfg = alembic_config(settings.database_url)
        cfg.attributes["connection"] = conn
        getattr(command, command_name)(cfg, revision)


def _schema_diff(settings) -> list:  # type: ignore[no-untyped-def, type-arg]
    with get_database(settings).engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True, "compare_server_default": False})
        return compare_metadata(ctx, models.metadata)


def test_0004_stuck_frames_downgrades_keeping_votes_and_upgrades_again(settings, db, toy_project, tokens) -> None:
    """Down to 0003 and up again: a frame with a lowered k gets its slot rows back, no vote is lost."""
    from app.models import FrameSlot, Vote
    from app.services import stuck, votes
    from app.services.users import user_for_token

    ids = [user_for_token(db, tokens[n]).id for n in ("a1", "a2", "researcher")]
    votes.cast_vote(db, ids[0], 1, "I")
    votes.cast_vote(db, ids[1], 1, "I")
    stuck.lower_k(db, ids[2], 1, 2, "test")
    _alembic(settings, "downgrade", "0003")
    with db.engine.connect() as conn:
        assert "frame_action" not in inspect(conn).get_table_names()
        assert "k_override" not in {c["name"] for c in inspect(conn).get_columns("frame")}
        assert conn.execute(text("SELECT count(*) FROM vote")).scalar() == 2
        assert sorted(r[0] for r in conn.execute(text("SELECT slot FROM frame_slot WHERE frame_id = 1"))) == [0, 1, 2]
        assert conn.execute(text("SELECT status FROM consensus WHERE frame_id = 1")).scalar() == "open"
    _alembic(settings, "upgrade", "head")
    assert _schema_diff(settings) == []
    with db.read() as s:
        assert len(s.exec(select(Vote)).all()) == 2
        assert len(s.exec(select(FrameSlot).where(FrameSlot.frame_id == 1)).all()) == 3


def test_0005_consensus_rule_downgrades_and_upgrades_naming_the_plurality(settings, db, toy_project, tokens) -> None:
    """2 of 4 votes: in review under the strict majority; down to 0004 (one rule: the most votes) it resolves
    as "majority"; up again the project keeps that rule, now named "plurality", and so does the frame."""
    from app.services import projects, votes
    from app.services.users import create_user, user_for_token

    create_user(db, "a4", "annotator", None)
    projects.update_project(db, "toy", k=4)
    ids = [user_for_token(db, tokens[n]).id for n in ("a1", "a2", "a3")]
    with db.read() as s:
        ids.append(s.exec(select(models.User.id).where(models.User.name == "a4")).one())
    for uid, label in zip(ids, ["N", "N", "G", "S"], strict=True):
        votes.cast_vote(db, uid, 1, label)
    with db.read() as s:
        assert s.get(models.Consensus, 1).status == "review"
    _alembic(settings, "downgrade", "0004")
    with db.engine.connect() as conn:
        assert "consensus_rule" not in {c["name"] for c in inspect(conn).get_columns("project")}
        row = conn.execute(text("SELECT status, label, method FROM consensus WHERE frame_id = 1")).one()
        assert tuple(row) == ("resolved", "N", "majority")
        assert conn.execute(text("SELECT count(*) FROM vote")).scalar() == 4
    _alembic(settings, "upgrade", "head")
    assert _schema_diff(settings) == []
    with db.read() as s:
        assert s.exec(select(models.Project.consensus_rule)).one() == "plurality"
        assert s.get(models.Consensus, 1).method == "plurality"
    assert votes.consensus_mismatches(db, 1) == []


def test_0006_quality_control_downgrades_and_upgrades_again(settings, db, toy_project, tokens) -> None:
    """A frame whose votes a reviewer rejected is in review; down to 0005 (no rejections) it resolves from its
    votes again, gold labels and reviews go, no vote is lost."""
    from app.services import quality, votes
    from app.services.users import user_for_token

    ids = [user_for_token(db, tokens[n]).id for n in ("a1", "a2", "a3", "researcher")]
    for uid in ids[:3]:
        votes.cast_vote(db, uid, 1, "N")
    quality.review_frame(db, ids[3], 1, "reject", "wrong")
    quality.set_gold(db, ids[3], 2, "I")
    _alembic(settings, "downgrade", "0005")
    with db.engine.connect() as conn:
        assert not {"gold_label", "frame_review"} & set(inspect(conn).get_table_names())
        row = conn.execute(text("SELECT status, label, method FROM consensus WHERE frame_id = 1")).one()
        assert tuple(row) == ("resolved", "N", "unanimous")
        assert conn.execute(text("SELECT count(*) FROM vote")).scalar() == 3
    _alembic(settings, "upgrade", "head")
    assert _schema_diff(settings) == []
    assert votes.consensus_mismatches(db, 1) == []


def test_0009_difficulty_suggester_downgrades_dropping_its_rows_and_upgrades_again(settings, db, toy_store) -> None:
    """Down to 0008 (no `difficulty` column): the difficulty suggestions go and the suggester falls back to the
    artifact source, so the older code never shows rows it cannot name; up again the column is back, empty."""
    from app.services import difficulty_suggestions, projects
    from app.services.imports import import_path
    from tests.support.difficulty import toy_labels

    projects.create_project(db, "lh", labels=[{"letter": "L"}, {"letter": "H"}], k=3)
    import_path(db, settings, "lh", toy_store, every=5, adaptive=False)
    assert difficulty_suggestions.import_difficulty(db, "lh", toy_labels(), user_id=None)["written"] == 18
    _alembic(settings, "downgrade", "0008")
    with db.engine.connect() as conn:
        assert "difficulty" not in {c["name"] for c in inspect(conn).get_columns("suggester")}
        assert conn.execute(text("SELECT count(*) FROM suggestion")).scalar() == 0
        assert conn.execute(text("SELECT source, display FROM suggester")).one() == ("artifact", "after")
    _alembic(settings, "upgrade", "head")
    assert _schema_diff(settings) == []
    with db.read() as s:
        assert s.exec(select(models.Suggester.difficulty)).one() is None


def test_0010_committee_downgrades_to_breadth_first_and_upgrades_again(settings, db, toy_project) -> None:
    """A project on the disagreement order with a committee: down to 0009 (no disagreement, no committee) it is
    breadth-first and its suggestions stay; up again it retrains one CNN until someone asks for a committee."""
    from app.services import suggestions

    with db.write() as s:
        s.add(models.Suggestion(frame_id=1, source="artifact", project_id=1, label="I", confidence=0.6, margin=0.2,
                                uncertainty=0.4, disagreement=0.3, probs={}))
    suggestions.update_suggester(db, settings, "toy", None, queue_order="disagreement", committee=3)
    _alembic(settings, "downgrade", "0009")
    with db.engine.connect() as conn:
        assert "disagreement" not in {c["name"] for c in inspect(conn).get_columns("suggestion")}
        assert "committee" not in {c["name"] for c in inspect(conn).get_columns("suggester")}
        assert conn.execute(text("SELECT queue_order FROM suggester")).scalar() == "breadth-first"
        assert conn.execute(text("SELECT count(*) FROM suggestion")).scalar() == 1
    _alembic(settings, "upgrade", "head")
    assert _schema_diff(settings) == []
    with db.read() as s:
        row = s.exec(select(models.Suggester)).one()
        assert row.committee == 1 and row.queue_order == "breadth-first"
        assert s.exec(select(models.Suggestion.disagreement)).one() is None
