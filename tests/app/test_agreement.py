"""Agreement numbers against the libraries called directly, the confusion matrix, the phase-grammar check,
votes per mode, and the simulated annotators."""

from __future__ import annotations

import subprocess
import sys

import krippendorff
import numpy as np
from sqlmodel import select
from statsmodels.stats.inter_rater import fleiss_kappa
from typer.testing import CliRunner

from app.models import Frame, User
from app.services import votes
from app.services.agreement import fleiss, grammar_breaks
from app.services.simulate import simulate_annotators
from app.services.users import user_for_token
from tests.support.app import client_for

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


def test_fleiss_matches_statsmodels() -> None:
    rng = np.random.default_rng(7)
    for raters, labels in ((2, 2), (3, 6), (5, 3)):
        table = np.stack([rng.multinomial(raters, rng.dirichlet(np.ones(labels))) for _ in range(40)]).astype(float)
        assert fleiss(table) == round(float(fleiss_kappa(table, method="fleiss")), 4)
    assert fleiss(np.array([[3.0, 0.0], [3.0, 0.0]])) is None  # every answer the same: kappa is undefined


def test_agreement_numbers_load_neither_statsmodels_nor_pandas() -> None:
    """The first agreement request of a server process must not pay for importing statsmodels (pandas and
    scipy.stats: seconds on a loaded machine, past a client's timeout)."""
    code = ("import sys, numpy as np; import app.main; from app.services.agreement import fleiss, kripp; "
            "t = np.array([[2.0, 1.0], [0.0, 3.0], [3.0, 0.0]]); fleiss(t); kripp(t); "
            "print(sorted(m for m in ('statsmodels', 'pandas', 'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300)
    assert out.stdout.strip() == "[]"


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


def test_mode_rates_charge_each_gap_to_the_action_that_ends_it(db, toy_project, tokens) -> None:
    import datetime as dt

    from app.models import VoteEvent
    from app.services.agreement import ACTIVE_GAP_CAP_S, MIN_ACTIVE_S, mode_rates

    frame = _frames(db)[0]
    u1, u2 = (user_for_token(db, tokens[n]).id for n in ("a1", "a2"))
    t0 = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    events = [
        (u1, "frame", 0, "I"), (u1, "frame", 5, "I"), (u1, "frame", 10, None),  # an undo: time, no vote
        *[(u1, "timeline", 40, "N") for _ in range(6)],  # one save: 30 s of marking, six votes
        (u1, "frame", 1000, "C"),  # after a break: the gap is capped
        (u2, "timeline", 7, "E"),  # another annotator: their first action
    ]
    with db.write() as s:
        for uid, mode, sec, new in events:
            s.add(VoteEvent(project_id=frame.project_id, frame_id=frame.id, user_id=uid, mode=mode,
                            old_label=None if new else "I", new_label=new, at=t0 + dt.timedelta(seconds=sec)))
    with db.read() as s:
        r = mode_rates(s, frame.project_id)
        mine = mode_rates(s, frame.project_id, u2)
    frame_s = MIN_ACTIVE_S + 5 + 5 + ACTIVE_GAP_CAP_S
    timeline_s = 30 + MIN_ACTIVE_S
    assert r["frame"]["votes"] == 3 and r["timeline"]["votes"] == 7
    assert r["frame"]["votes_per_minute"] == round(3 / (frame_s / 60), 4)
    assert r["timeline"]["votes_per_minute"] == round(7 / (timeline_s / 60), 4)
    assert r["timeline"]["active_minutes"] == round(timeline_s / 60, 4)
    assert mine == {"timeline": {"votes": 1, "active_minutes": round(MIN_ACTIVE_S / 60, 4),
                                 "votes_per_minute": round(1 / (MIN_ACTIVE_S / 60), 4)}}


def test_votes_per_minute_by_mode_for_annotators(app, db, toy_project, tokens) -> None:
    import datetime as dt

    from sqlalchemy import update

    from app.models import VoteEvent
    from app.services import users

    a1, a2 = client_for(app, tokens["a1"]), client_for(app, tokens["a2"])
    empty = a1.get("/api/projects/toy").json()
    assert empty["votes_per_minute"] == {"frame": None, "timeline": None}
    assert empty["progress"]["votes_per_minute"] == {"frame": None, "timeline": None}
    frame = a1.get("/api/projects/toy/next").json()
    for _ in range(4):  # four votes 6 s apart
        frame = a1.put(f"/api/frames/{frame['id']}/vote?next=1", json={"label": "I"}).json()["next"]
    episode = a1.get("/api/projects/toy/episodes").json()[1]["id"]
    assert a1.put(f"/api/episodes/{episode}/timeline", json={"segments": [{"start": 0, "end": 39, "label": "I"}]}
                  ).json()["voted"] == 9  # 30 s after the last frame vote
    a1_id = user_for_token(db, tokens["a1"]).id
    with db.write() as s:  # the events' times as if a person had taken them
        ids = s.exec(select(VoteEvent.id).where(VoteEvent.user_id == a1_id).order_by(VoteEvent.id)).all()
        t0 = s.get(VoteEvent, ids[0]).at
        for n, eid in enumerate(ids):
            seconds = 6 * min(n, 3) + (30 if n >= 4 else 0)
            s.execute(update(VoteEvent).where(VoteEvent.id == eid).values(at=t0 + dt.timedelta(seconds=seconds)))
    # A simulated annotator votes at machine speed: left out of the project-wide numbers.
    sim = users.create_user(db, "sim-z", "annotator", None, simulated=True)
    for f in _frames(db)[9:12]:
        votes.cast_vote(db, sim.id, f.id, "N")
    expect = {"frame": round(4 / (19 / 60), 4), "timeline": round(9 / (30 / 60), 4)}
    assert a1.get("/api/projects/toy").json()["progress"]["votes_per_minute"] == expect
    other = a2.get("/api/projects/toy").json()  # an annotator reads the project-wide numbers too
    assert other["votes_per_minute"] == expect
    assert other["progress"]["votes_per_minute"] == {"frame": None, "timeline": None}
    by_mode = client_for(app, tokens["researcher"]).get("/api/projects/toy/agreement").json()["votes_per_minute_by_mode"]
    assert {m: v["votes_per_minute"] for m, v in by_mode.items()} == expect  # the agreement page says the same
