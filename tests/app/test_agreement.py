"""Agreement numbers against the libraries called directly, the confusion matrix, the phase-grammar check,
votes per mode, and the simulated annotators."""

from __future__ import annotations

import krippendorff
import numpy as np
from sqlmodel import select
from statsmodels.stats.inter_rater import fleiss_kappa
from typer.testing import CliRunner

from app.models import Frame, User
from app.services import votes
from app.services.agreement import grammar_breaks
from app.services.simulate import simulate_annotators
from app.services.users import user_for_token
from tests.app.conftest import client_for

LETTERS = list("INGSCE")


def _frames(db) -> list[Frame]:  # type: ignore[no-untyped-def]
    with db.read() as s:
        return list(s.exec(select(Frame).order_by(Frame.seq)).all())


def test_kappa_alpha_confusion_match_the_libraries(app, db, toy_project, tokens) -> None:
    ids = [user_for_token(db, tokens[n]).id for n in ("a1", "a2", "a3")]
    rng = np.random.default_rng(3)
    frames = _frames(db)
    answers = {}
    for f in frames:
        truth = f.phase
        row = [truth if rng.random() < 0.7 else rng.choice(["N", "G", "C"]) for _ in ids]
        answers[f.id] = row
        for uid, label in zip(ids, row, strict=True):
            votes.cast_vote(db, uid, f.id, label)
    a = client_for(app, tokens["researcher"]).get("/api/projects/toy/agreement").json()
    # Fleiss: frames x letters counts; Krippendorff: annotators x frames codes (a different input form).
    table = np.array([[row.count(x) for x in LETTERS] for row in answers.values()], dtype=float)
    assert a["fleiss_kappa"] == round(float(fleiss_kappa(table, method="fleiss")), 4)
    codes = np.array([[LETTERS.index(answers[f.id][j]) for f in frames] for j in range(3)], dtype=float)
    assert a["krippendorff_alpha"] == round(float(krippendorff.alpha(reliability_data=codes,
                                                                     level_of_measurement="nominal")), 4)
    n_col = LETTERS.index("N")
    binary = np.stack([table[:, n_col], 3 - table[:, n_col]], axis=1)
    assert a["per_label"]["N"]["fleiss_kappa"] == round(float(fleiss_kappa(binary)), 4)
    # The confusion matrix counts ordered pairs of different annotators on a frame: symmetric, sums to n*k*(k-1).
    m = np.array(a["confusion"]["matrix"])
    assert (m == m.T).all() and m.sum() == len(frames) * 3 * 2
    expect_ng = sum(row.count("N") * row.count("G") for row in answers.values())
    assert m[a["confusion"]["labels"].index("N"), a["confusion"]["labels"].index("G")] == expect_ng
    assert a["progress"]["votes"] == 54 and a["progress"]["done"] == 1.0
    assert {x["user"] for x in a["annotators"]} == {"a1", "a2", "a3"}
    assert all(0 <= x["agreement_with_consensus"] <= 1 and x["votes_per_hour"] > 0 for x in a["annotators"])
    assert a["votes_per_minute_by_mode"]["frame"]["votes"] == 54


def test_phase_grammar_flags_where_the_order_breaks(app, db, toy_project, tokens) -> None:
    ids = [user_for_token(db, tokens[n]).id for n in ("a1", "a2", "a3")]
    frames = [f for f in _frames(db)]
    first_episode = frames[0].episode_id
    for f in frames:
        label = f.phase
        if f.episode_id == first_episode and f.index == 30:
            label = "N"  # back to Near in the middle of Continuous pushing
        for uid in ids:
            votes.cast_vote(db, uid, f.id, label)
    g = client_for(app, tokens["researcher"]).get("/api/projects/toy/agreement").json()["phase_grammar"]
    assert g["episodes_checked"] == 2 and g["episodes_flagged"] == 1
    flagged = g["flagged"][0]
    assert flagged["episode_id"] == first_episode and flagged["sequence"] == "I N C N E"
    assert flagged["breaks"] == [{"index": 30, "frame_id": next(f.id for f in frames if f.episode_id == first_episode
                                                              and f.index == 30),
                                  "label": "N", "after": "C", "after_index": 25}]


def test_grammar_breaks_rules() -> None:
    seq = lambda s: [(i, i, x) for i, x in enumerate(s)]  # noqa: E731
    assert grammar_breaks(seq("IINNGGSSCEE")) == []
    assert grammar_breaks(seq("INGSGCE")) == []  # G, S and C are one stage
    assert grammar_breaks(seq("NIE"))[0]["index"] == 1
    assert [b["index"] for b in grammar_breaks(seq("INEGE"))] == [3]
    assert grammar_breaks(seq("IXN")) == []  # letters outside the grammar are ignored


def test_simulated_annotators_fill_the_queue_and_are_marked(app, db, toy_project, tokens, settings, monkeypatch) -> None:
    out = simulate_annotators(db, "toy", users=8, accuracy=0.85, confusion="near-grab", seed=7)
    assert out["votes"] == 18 * 3 and len(out["users"]) == 8
    assert votes.consensus_mismatches(db, _frames(db)[0].project_id) == []
    with db.read() as s:
        sims = s.exec(select(User).where(User.name.like("sim-%"))).all()
    assert len(sims) == 8 and all(u.is_simulated and u.password_hash is None for u in sims)
    a = client_for(app, tokens["researcher"]).get("/api/projects/toy/agreement").json()
    assert a["annotators"] and all(x["simulated"] for x in a["annotators"])
    assert a["consensus_vs_oracle"] >= 0.7
    detail = client_for(app, tokens["researcher"]).get(f"/api/frames/{_frames(db)[0].id}").json()
    assert all(v["simulated"] for v in detail["votes"])
    # The CLI: a second run has nothing left to do; bad options are one clear error.
    from app.cli import commands_labels  # noqa: F401
    from app.cli.groups import root
    from app.core.config import reset_settings_cache

    monkeypatch.setenv("DASIP_DATA_DIR", str(settings.data_dir))
    monkeypatch.setenv("DASIP_DATABASE_URL", settings.database_url)
    reset_settings_cache()
    try:
        r = CliRunner().invoke(root, ["simulate-annotators", "--project", "toy", "--users", "8"])
        assert r.exit_code == 0 and '"votes": 0' in r.output
        r = CliRunner().invoke(root, ["simulate-annotators", "--project", "toy", "--confusion", "random"])
        assert r.exit_code != 0
    finally:
        reset_settings_cache()
