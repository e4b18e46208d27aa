"""Agreement and quality of a project's votes.

Fleiss' kappa (a few lines of numpy, checked against statsmodels in the tests) over frames with k label votes
(no "unsure"); Krippendorff's alpha (krippendorff, nominal) over every frame with at least two label votes;
both also per label, one-vs-rest. The annotator-vs-annotator confusion matrix counts, for every frame, each
ordered pair of different annotators' answers (so it is symmetric; the paper's N vs G boundary shows as a
large N/G cell). Per annotator: votes, agreement with the consensus, agreement with the oracle phase where the
source had one, votes per hour. Annotators against the machine suggestions and the suggester against the
consensus (app.services.suggestions). Votes per minute by mode (frame vs episode-timeline; `mode_rates`, which
GET /api/projects/{project} also serves to annotators). The phase-grammar check flags episodes whose consensus
sequence breaks I -> N -> G/S/C -> E and says where.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import text
from sqlmodel import Session, select

from app.core.db import Database
from app.models import UNSURE, Consensus, ConsensusStatus, Episode, Frame, GoldLabel, User, Vote, VoteEvent
from app.services.labels import letters
from app.services.projects import get_project, project_counts
from app.services.quality import reviews_by_voter
from app.services.suggestions import agreement_report

# Expected order of the paper's phases; G, S and C are one stage (a task uses one or several of them).
PHASE_RANK = {"I": 0, "N": 1, "G": 2, "S": 2, "C": 2, "E": 3}
ACTIVE_GAP_CAP_S = 120.0  # a longer pause between two votes counts as a break, not as labelling time
MIN_ACTIVE_S = 1.0  # what an annotator's first action costs (no earlier event to measure from)
MODES = ("frame", "timeline")


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else round(float(x), 4)


def fleiss(table: np.ndarray) -> float | None:
    """Fleiss' kappa of a (frames, labels) count table whose rows all sum to the same number of raters.

    Computed here rather than with statsmodels: importing statsmodels loads pandas and scipy.stats (seconds on a
    loaded machine), which the first agreement request of a server process would pay."""
    if table.shape[0] < 2 or table.sum() == 0:
        return None
    raters = table.sum(axis=1).max()
    with np.errstate(all="ignore"):
        observed = ((table * table).sum(axis=1) - raters) / (raters * (raters - 1.0))
        expected = float(((table.sum(axis=0) / table.sum()) ** 2).sum())
        return _num((observed.mean() - expected) / (1.0 - expected))


def kripp(value_counts: np.ndarray) -> float | None:
    import krippendorff

    usable = value_counts[value_counts.sum(axis=1) >= 2]
    if usable.shape[0] < 2 or np.count_nonzero(usable.sum(axis=0)) < 2:
        return None  # alpha is undefined when every answer is the same value
    with np.errstate(all="ignore"):
        return _num(krippendorff.alpha(value_counts=usable, level_of_measurement="nominal"))


def active_seconds(times: list[float]) -> float:
    """Labelling time from sorted event times: the gaps between events, each capped, at least MIN_ACTIVE_S a vote."""
    if not times:
        return 0.0
    gaps = np.diff(np.asarray(times)) if len(times) > 1 else np.zeros(0)
    return float(np.minimum(gaps, ACTIVE_GAP_CAP_S).sum()) + MIN_ACTIVE_S


_RATES_SQL = """
WITH e AS (
  SELECT ve.mode AS mode,
         CASE WHEN ve.old_label IS NULL AND ve.new_label IS NOT NULL THEN 1 ELSE 0 END AS is_new,
         {gap} AS gap
  FROM vote_event ve {join}
  WHERE ve.project_id = :project {where}
)
SELECT mode, SUM(is_new),
       SUM(CASE WHEN gap IS NULL THEN :first WHEN gap > :cap THEN :cap WHEN gap < 0 THEN 0 ELSE gap END)
FROM e GROUP BY mode ORDER BY mode
"""
_WINDOW = "OVER (PARTITION BY ve.user_id ORDER BY ve.at, ve.id)"
_GAP = {
    "sqlite": f"(julianday(ve.at) - LAG(julianday(ve.at)) {_WINDOW}) * 86400.0",
    "postgresql": f"EXTRACT(EPOCH FROM (ve.at - LAG(ve.at) {_WINDOW}))",
}


def mode_rates(session: Session, project_id: int, user_id: int | None = None) -> dict[str, dict[str, Any]]:
    """Votes per minute of active labelling time by mode: every person's (simulated annotators vote at machine
    speed, so they are left out), or only `user_id`'s.

    Each vote event is charged the time since the same annotator's previous event (capped at ACTIVE_GAP_CAP_S:
    a longer pause is a break), in the mode of the event that ends the gap; so the minutes spent marking an
    episode's timeline count for the timeline save that follows them, even right after frame-by-frame votes.
    The events of one request (a timeline save) share one time: only the first carries the gap. An annotator's
    first event costs MIN_ACTIVE_S. Only new votes count as votes; changes and undos take time but add none.
    One SQL query (a window function): the project page and the timeline page call it on every load."""
    dialect = session.get_bind().dialect.name
    if user_id is None:
        join, where, params = 'JOIN "user" u ON u.id = ve.user_id', "AND NOT u.is_simulated", {}
    else:
        join, where, params = "", "AND ve.user_id = :user", {"user": user_id}
    sql = _RATES_SQL.format(gap=_GAP.get(dialect, _GAP["postgresql"]), join=join, where=where)
    rows = session.execute(
        text(sql), {"project": project_id, "first": MIN_ACTIVE_S, "cap": ACTIVE_GAP_CAP_S, **params}
    ).all()
    out: dict[str, dict[str, Any]] = {}
    for mode, votes, seconds in rows:
        seconds = float(seconds or 0.0)
        out[mode] = {
            "votes": int(votes or 0),
            "active_minutes": _num(seconds / 60),
            "votes_per_minute": _num(int(votes or 0) / (seconds / 60)) if seconds > 0 else None,
        }
    return out


def votes_per_minute(rates: dict[str, dict[str, Any]]) -> dict[str, float | None]:
    """{"frame": x, "timeline": y} (None where a mode has no votes yet), from `mode_rates`."""
    return {mode: (rates.get(mode) or {}).get("votes_per_minute") for mode in MODES}


def grammar_breaks(sequence: list[tuple[int, int, str]]) -> list[dict[str, Any]]:
    """Where a consensus sequence [(index, frame_id, label)] in step order breaks I -> N -> G/S/C -> E."""
    breaks = []
    best = -1
    prev: tuple[int, int, str] | None = None
    for index, frame_id, label in sequence:
        rank = PHASE_RANK.get(label)
        if rank is None:
            continue
        if rank < best and prev is not None:
            breaks.append({"index": index, "frame_id": frame_id, "label": label, "after": prev[2],
                           "after_index": prev[0]})
        best = max(best, rank)
        prev = (index, frame_id, label)
    return breaks


@dataclass
class _ProjectVotes:
    """What the agreement report reads from the database, in one read transaction."""

    project: Any
    counts: dict[str, Any]
    letters: list[str]
    votes: list[Any]  # (frame_id, user_id, label, mode)
    frames: list[Any]  # (frame_id, episode_id, index, phase, consensus status, consensus label), in frame order
    episodes: dict[int, Episode]
    events: list[Any]  # (user_id, mode, at, old_label, new_label), in time order
    users: dict[int, User]
    by_mode: dict[str, dict[str, Any]]
    gold: dict[int, str]  # frame id -> a researcher's known answer
    reviews: dict[int, Counter]  # annotator id -> {"accepted": n, "rejected": n} of the frames they voted


FrameInfo = tuple[int, int, str | None, str | None, str | None]  # episode_id, index, phase, status, consensus


def agreement(db: Database, project_name: str) -> dict[str, Any]:
    """The agreement report of a project: kappa and alpha (overall and per label), the annotator confusion,
    per-annotator quality and rates, the consensus against the oracle phase and the phase-grammar check."""
    data = _read(db, project_name)
    project, letter_list = data.project, data.letters
    cats = letter_list + [UNSURE]
    col = {c: i for i, c in enumerate(cats)}
    by_frame: dict[int, list[tuple[int, str]]] = defaultdict(list)
    for fid, uid, label, _mode in data.votes:
        by_frame[fid].append((uid, label))
    info: dict[int, FrameInfo] = {fid: (eid, idx, phase, status, label)
                                  for fid, eid, idx, phase, status, label in data.frames}
    fids = sorted(by_frame)
    vc = _vote_counts(by_frame, fids, col, len(letter_list))
    full = vc[vc.sum(axis=1) == project.k] if len(fids) else vc
    grammar, episodes_checked, consensus_vs_oracle = _consensus_checks(info, data.episodes)
    counts = data.counts
    return {
        "project": project.name,
        "k": project.k,
        "labels": letter_list,
        "progress": {**counts, "done": _num(counts["votes"] / counts["votes_needed"]) if counts["votes_needed"] else None},
        "frames_voted": len(fids),
        "fleiss_kappa": fleiss(full),
        "fleiss_frames": int(full.shape[0]),
        "krippendorff_alpha": kripp(vc),
        "per_label": _per_label(vc, letter_list, project.k),
        "confusion": _confusion(by_frame, fids, cats, col),
        "annotators": _annotators(by_frame, fids, info, data),
        "votes_per_minute_by_mode": data.by_mode,
        "review": counts["review"],
        "consensus_vs_oracle": consensus_vs_oracle,
        "phase_grammar": {
            "checked": bool(set(PHASE_RANK) & set(letter_list)),
            "episodes_checked": episodes_checked,
            "episodes_flagged": len(grammar),
            "flagged": grammar,
        },
        # annotators vs the machine suggestions, and the suggester vs the consensus (never part of the above)
        "suggester": agreement_report(db, project, data.votes, info,
                                      {uid: u.name for uid, u in data.users.items()}),
    }


def _read(db: Database, project_name: str) -> _ProjectVotes:
    with db.read() as session:
        project = get_project(session, project_name)
        counts, letter_list = project_counts(session, project), letters(project)
        votes = session.exec(
            select(Vote.frame_id, Vote.user_id, Vote.label, Vote.mode)
            .join(Frame, Frame.id == Vote.frame_id)
            .where(Frame.project_id == project.id)
        ).all()
        frames = session.exec(
            select(Frame.id, Frame.episode_id, Frame.index, Frame.phase, Consensus.status, Consensus.label)
            .join(Consensus, Consensus.frame_id == Frame.id, isouter=True)
            .where(Frame.project_id == project.id)
            .order_by(Frame.seq)
        ).all()
        episodes = {e.id: e for e in session.exec(select(Episode).where(Episode.project_id == project.id)).all()}
        events = session.exec(
            select(VoteEvent.user_id, VoteEvent.mode, VoteEvent.at, VoteEvent.old_label, VoteEvent.new_label)
            .where(VoteEvent.project_id == project.id)
            .order_by(VoteEvent.at, VoteEvent.id)
        ).all()
        ids = {v[1] for v in votes} | {e[0] for e in events}
        users = {u.id: u for u in session.exec(select(User).where(User.id.in_(ids))).all()}
        gold = dict(session.exec(select(GoldLabel.frame_id, GoldLabel.label).where(GoldLabel.project_id == project.id)).all())
        return _ProjectVotes(project=project, counts=counts, letters=letter_list, votes=votes, frames=frames, episodes=episodes, events=events, users=users,
                             by_mode=mode_rates(session, project.id), gold=gold,
                             reviews=reviews_by_voter(session, project.id))


def _vote_counts(by_frame: dict[int, list[tuple[int, str]]], fids: list[int], col: dict[str, int],
                 n_labels: int) -> np.ndarray:
    """(frames, labels) label votes per frame ("unsure" left out)."""
    vc = np.zeros((len(fids), n_labels), dtype=float)
    for r, fid in enumerate(fids):
        for _uid, label in by_frame[fid]:
            if label != UNSURE:
                vc[r, col[label]] += 1
    return vc


def _per_label(vc: np.ndarray, letter_list: list[str], k: int) -> dict[str, dict[str, Any]]:
    """Kappa (frames with k votes) and alpha of each label against the rest, and its vote count."""
    out = {}
    for j, letter in enumerate(letter_list):
        yes = vc[:, j]
        binary = np.stack([yes, vc.sum(axis=1) - yes], axis=1) if len(vc) else np.zeros((0, 2))
        binary_full = binary[binary.sum(axis=1) == k] if len(vc) else binary
        out[letter] = {
            "fleiss_kappa": fleiss(binary_full),
            "krippendorff_alpha": kripp(binary),
            "votes": int(yes.sum()),
        }
    return out


def _confusion(by_frame: dict[int, list[tuple[int, str]]], fids: list[int], cats: list[str],
               col: dict[str, int]) -> dict[str, Any]:
    """Each ordered pair of different annotators' answers on a frame, and the ten most confused label pairs."""
    confusion = np.zeros((len(cats), len(cats)), dtype=int)
    for fid in fids:
        answers = [col[label] for _uid, label in by_frame[fid]]
        for a in range(len(answers)):
            for b in range(len(answers)):
                if a != b:
                    confusion[answers[a], answers[b]] += 1
    pairs = []
    for a in range(len(cats)):
        for b in range(a + 1, len(cats)):
            if confusion[a, b]:
                pairs.append({"labels": [cats[a], cats[b]], "count": int(confusion[a, b])})
    pairs.sort(key=lambda p: -p["count"])
    return {"labels": cats, "matrix": confusion.tolist(), "top_pairs": pairs[:10]}


def _annotators(by_frame: dict[int, list[tuple[int, str]]], fids: list[int], info: dict[int, FrameInfo],
                data: _ProjectVotes) -> list[dict[str, Any]]:
    """Per annotator (by name): votes, unsure answers, agreement with the consensus and the oracle, votes/hour."""
    per_user: dict[int, Counter] = defaultdict(Counter)
    for fid in fids:
        _eid, _idx, phase, status, cons = info.get(fid, (None, None, None, None, None))
        for uid, label in by_frame[fid]:
            c = per_user[uid]
            c["votes"] += 1
            c["unsure"] += label == UNSURE
            if status == ConsensusStatus.resolved.value and cons is not None:
                c["with_consensus"] += 1
                c["agree"] += label == cons
            if phase is not None:
                c["with_oracle"] += 1
                c["oracle_agree"] += label == phase
            if fid in data.gold:
                c["gold"] += 1
                c["gold_correct"] += label == data.gold[fid]
    times: dict[int, list[float]] = defaultdict(list)
    for uid, _mode, at, _old, _new in data.events:
        times[uid].append(at.timestamp())
    users = data.users
    annotators = []
    for uid, c in sorted(per_user.items(), key=lambda kv: users[kv[0]].name if kv[0] in users else ""):
        user = users.get(uid)
        hours = active_seconds(times.get(uid, [])) / 3600
        annotators.append(
            {
                "user": user.name if user else str(uid),
                "simulated": bool(user and user.is_simulated),
                "votes": c["votes"],
                "unsure": c["unsure"],
                "agreement_with_consensus": _num(c["agree"] / c["with_consensus"]) if c["with_consensus"] else None,
                "agreement_with_oracle": _num(c["oracle_agree"] / c["with_oracle"]) if c["with_oracle"] else None,
                "votes_per_hour": _num(c["votes"] / hours) if hours > 0 else None,
                "gold_votes": c["gold"],
                "gold_accuracy": _num(c["gold_correct"] / c["gold"]) if c["gold"] else None,
                "accepted": data.reviews.get(uid, Counter())["accepted"],
                "rejected": data.reviews.get(uid, Counter())["rejected"],
            }
        )
    return annotators


def _consensus_checks(info: dict[int, FrameInfo], episodes: dict[int, Episode],
                      ) -> tuple[list[dict[str, Any]], int, float | None]:
    """The resolved consensus per episode: (episodes whose sequence breaks the phase grammar, in episode order;
    how many episodes were checked; the share of frames whose consensus is the oracle phase)."""
    seqs: dict[int, list[tuple[int, int, str]]] = defaultdict(list)
    oracle_total = oracle_agree = 0
    for fid, (eid, idx, phase, status, label) in info.items():
        if status == ConsensusStatus.resolved.value and label is not None:
            seqs[eid].append((idx, fid, label))
            if phase is not None:
                oracle_total += 1
                oracle_agree += label == phase
    grammar = []
    for eid, seq in seqs.items():
        seq.sort()
        breaks = grammar_breaks(seq)
        if breaks:
            runs = [seq[0][2]]
            for _i, _f, label in seq[1:]:
                if label != runs[-1]:
                    runs.append(label)
            ep = episodes.get(eid)
            grammar.append({"episode_id": eid, "episode": ep.name if ep else str(eid), "sequence": " ".join(runs),
                            "breaks": breaks})
    grammar.sort(key=lambda g: episodes[g["episode_id"]].position if g["episode_id"] in episodes else 0)
    return grammar, len(seqs), _num(oracle_agree / oracle_total) if oracle_total else None
