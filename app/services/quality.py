"""Quality control: gold frames, reviewers' accept / reject of a frame's votes, undo of an adjudication, a
spot-check sample of agreed frames, and each annotator's own quality.

- **Gold frames**: a researcher's known answer for a frame (`gold_label`). The frame stays in the queue like any
  other and nothing an annotator reads says it is gold; the votes on it give each annotator's accuracy. It does
  not change the consensus (an adjudication does that).
- **Review decisions**: a reviewer accepts or rejects the votes of a frame that has all of them, with a comment
  (`frame_review`, one current decision per frame, its history in `frame_action`). The frame's annotators see
  the decision and the comment. A rejected frame goes to review (reason "rejected") until a researcher
  adjudicates it or the rejection is withdrawn; the decision is kept on the consensus row
  (`review_decision`), so the vote path reads it with the frame's lock and no extra query.
- **Undo of an adjudication**: restores what the frame's last adjudication replaced (an earlier decision, or
  none), as recorded in `frame_action`; undoing again goes further back.
Every change is one write transaction holding the frame's row lock, like a vote.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from typing import Any

from sqlalchemy import func
from sqlmodel import Session, select

from app.core.db import Database
from app.models import (
    UNSURE,
    Consensus,
    ConsensusStatus,
    Episode,
    Frame,
    FrameAction,
    FrameReview,
    GoldLabel,
    User,
    Vote,
    utcnow,
)
from app.services.errors import Conflict, Invalid, NotFound
from app.services.labels import check_label
from app.services.votes import consensus_dict, frame_k, load_state, record_action, refresh_consensus

COMMENT_MAX = 1000
DECISIONS = {"accept": "accepted", "reject": "rejected"}
ADJUDICATION_ACTIONS = ("adjudicate", "withdraw", "undo_adjudication")


def _image_url(frame_id: int) -> str:
    return f"/api/frames/{frame_id}/image"


# ---- gold frames ----

def set_gold(db: Database, researcher_id: int, frame_id: int, label: str | None) -> dict[str, Any]:
    """Make the frame gold with `label` (one of the project's letters), or (None) stop it being gold."""

    def tx(session: Session) -> dict[str, Any]:
        state = load_state(session, frame_id)
        row = session.get(GoldLabel, frame_id)
        if label is None:
            if row is None:
                raise NotFound(f"frame {frame_id} is not a gold frame")
            session.delete(row)
            record_action(session, state, researcher_id, "ungold", {"label": row.label})
            return {"frame_id": frame_id, "gold": None}
        value = check_label(state.project, label)
        if value == UNSURE:
            raise Invalid("label: a gold answer must be one of the project's letters")
        if row is None:
            row = GoldLabel(frame_id=frame_id, project_id=state.frame.project_id, label=value, created_by=researcher_id)
        else:
            row.label, row.created_by, row.created_at = value, researcher_id, utcnow()
        session.add(row)
        record_action(session, state, researcher_id, "gold", {"label": value})
        return {"frame_id": frame_id, "gold": value}

    return db.run_write(tx)


def gold_report(session: Session, project_id: int) -> dict[str, Any]:
    """The project's gold frames (with the votes they got) and each annotator's accuracy on them."""
    golds = session.exec(
        select(GoldLabel, Frame, Episode).join(Frame, Frame.id == GoldLabel.frame_id)
        .join(Episode, Episode.id == Frame.episode_id)
        .where(GoldLabel.project_id == project_id).order_by(Frame.seq)
    ).all()
    ids = [g.frame_id for g, _, _ in golds]
    votes: dict[int, list[tuple[str, str]]] = defaultdict(list)
    for start in range(0, len(ids), 2000):
        for fid, name, label in session.exec(
            select(Vote.frame_id, User.name, Vote.label).join(User, User.id == Vote.user_id)
            .where(Vote.frame_id.in_(ids[start : start + 2000]))
        ).all():
            votes[fid].append((name, label))
    frames, per_user = [], defaultdict(Counter)
    for gold, frame, episode in golds:
        answers = votes.get(frame.id, [])
        for name, label in answers:
            per_user[name]["votes"] += 1
            per_user[name]["correct"] += label == gold.label
        frames.append({"frame_id": frame.id, "image_url": _image_url(frame.id), "episode": episode.name,
                       "index": frame.index, "label": gold.label, "votes": len(answers),
                       "correct": sum(1 for _, label in answers if label == gold.label)})
    annotators = [{"user": name, "votes": c["votes"], "correct": c["correct"], "accuracy": round(c["correct"] / c["votes"], 4)}
                  for name, c in sorted(per_user.items())]
    return {"frames": frames, "annotators": annotators}


# ---- reviewers' decisions ----

def review_frame(db: Database, reviewer_id: int, frame_id: int, decision: str | None, comment: str = "") -> dict[str, Any]:
    """Accept or reject the votes of a frame that has all of them (None withdraws the decision)."""
    text = (comment or "").strip()
    if len(text) > COMMENT_MAX:
        raise Invalid(f"comment: at most {COMMENT_MAX} characters")
    if decision is not None and decision not in DECISIONS:
        raise Invalid(f"decision: {decision!r} is not 'accept' or 'reject'")
    if decision == "reject" and not text:
        raise Invalid("comment: say what is wrong, so the annotators can learn from it")

    def tx(session: Session) -> dict[str, Any]:
        state = load_state(session, frame_id)
        if state.consensus is None:
            refresh_consensus(session, state)
        cons = state.consensus
        row = session.get(FrameReview, frame_id)
        if decision is None:
            if row is None:
                raise NotFound(f"frame {frame_id} has no review decision to withdraw")
            session.delete(row)
            cons.review_decision = None
            record_action(session, state, reviewer_id, "withdraw_review", {"decision": row.decision})
        else:
            if len(state.votes) < frame_k(state):
                raise Conflict(f"frame {frame_id} has {len(state.votes)} of its {frame_k(state)} votes: review it "
                               "when it has them all")
            if cons.adjudicated_label is not None and decision == "reject":
                raise Conflict(f"frame {frame_id} is adjudicated: undo the adjudication to reject its votes")
            value = DECISIONS[decision]
            if row is None:
                row = FrameReview(frame_id=frame_id, project_id=state.frame.project_id, decision=value)
            row.decision, row.comment, row.reviewer_id, row.at = value, text, reviewer_id, utcnow()
            row.label = cons.label
            session.add(row)
            cons.review_decision = value
            record_action(session, state, reviewer_id, decision, {"comment": text, "label": cons.label})
        out = consensus_dict(refresh_consensus(session, state), state.project)
        return {"frame_id": frame_id, "decision": cons.review_decision, "comment": text if decision else None,
                "consensus": out}

    return db.run_write(tx)


def spot_check(session: Session, project_id: int, n: int) -> list[dict[str, Any]]:
    """A random sample of agreed frames (resolved from the votes, not adjudicated, not reviewed yet)."""
    reviewed = select(FrameReview.frame_id).where(FrameReview.project_id == project_id)
    rows = session.exec(
        select(Frame.id, Frame.index, Episode.name, Consensus.label, Consensus.method)
        .join(Consensus, Consensus.frame_id == Frame.id).join(Episode, Episode.id == Frame.episode_id)
        .where(Consensus.project_id == project_id, Consensus.status == ConsensusStatus.resolved.value,
               Consensus.adjudicated_label.is_(None), Frame.id.not_in(reviewed))
        .order_by(func.random()).limit(n)
    ).all()
    return [{"id": fid, "image_url": _image_url(fid), "index": idx, "episode": ep, "label": label, "method": method}
            for fid, idx, ep, label, method in rows]


# ---- undo of an adjudication ----

def undo_adjudication(db: Database, researcher_id: int, frame_id: int) -> dict[str, Any]:
    """Put back what the frame's last adjudication (or withdrawal) replaced."""

    def tx(session: Session) -> dict[str, Any]:
        state = load_state(session, frame_id)
        last = session.exec(
            select(FrameAction).where(FrameAction.frame_id == frame_id,
                                      FrameAction.action.in_(("adjudicate", "withdraw")))
            .order_by(FrameAction.id.desc())
        ).all()
        target = next((a for a in last if not a.detail.get("undone")), None)
        if target is None:
            raise Conflict(f"frame {frame_id} has no adjudication to undo")
        cons = state.consensus
        restore = target.detail.get("from")
        current = cons.adjudicated_label
        target.detail = {**target.detail, "undone": True}
        session.add(target)
        if restore is None:
            cons.adjudicated_label, cons.adjudicated_by, cons.adjudicated_at = None, None, None
        else:
            cons.adjudicated_label, cons.adjudicated_by, cons.adjudicated_at = restore, researcher_id, utcnow()
        record_action(session, state, researcher_id, "undo_adjudication", {"from": current, "to": restore,
                                                                           "undoes": target.id})
        return consensus_dict(refresh_consensus(session, state), state.project)

    return db.run_write(tx)


def adjudications(session: Session, project_id: int, limit: int = 50) -> list[dict[str, Any]]:
    """The project's latest adjudications that are still in force, newest first (for the undo list)."""
    rows = session.exec(
        select(Consensus.frame_id, Consensus.adjudicated_label, Consensus.adjudicated_at, User.name, Frame.index,
               Episode.name)
        .join(Frame, Frame.id == Consensus.frame_id).join(Episode, Episode.id == Frame.episode_id)
        .join(User, User.id == Consensus.adjudicated_by, isouter=True)
        .where(Consensus.project_id == project_id, Consensus.adjudicated_label.is_not(None))
        .order_by(Consensus.adjudicated_at.desc()).limit(limit)
    ).all()
    return [{"frame_id": fid, "image_url": _image_url(fid), "label": label, "at": at.isoformat() if at else None,
             "by": name, "index": idx, "episode": ep} for fid, label, at, name, idx, ep in rows]


# ---- what annotators see of their own work ----

def reviews_by_voter(session: Session, project_id: int) -> dict[int, Counter]:
    """Per annotator id: how many of the frames they voted a reviewer accepted / rejected."""
    out: dict[int, Counter] = defaultdict(Counter)
    for uid, decision, n in session.exec(
        select(Vote.user_id, FrameReview.decision, func.count()).join(FrameReview, FrameReview.frame_id == Vote.frame_id)
        .where(FrameReview.project_id == project_id).group_by(Vote.user_id, FrameReview.decision)
    ).all():
        out[uid][decision] = n
    return out


def my_quality(session: Session, project_id: int, user_id: int) -> dict[str, Any]:
    """The caller's own agreement with the consensus, accuracy on gold frames (which frames are gold is not
    said), and the reviewers' decisions and comments on frames they voted."""
    agree = total = 0
    for label, cons in session.exec(
        select(Vote.label, Consensus.label).join(Consensus, Consensus.frame_id == Vote.frame_id)
        .where(Vote.user_id == user_id, Consensus.project_id == project_id,
               Consensus.status == ConsensusStatus.resolved.value)
    ).all():
        total += 1
        agree += label == cons
    gold_votes = gold_correct = 0
    for label, gold in session.exec(
        select(Vote.label, GoldLabel.label).join(GoldLabel, GoldLabel.frame_id == Vote.frame_id)
        .where(Vote.user_id == user_id, GoldLabel.project_id == project_id)
    ).all():
        gold_votes += 1
        gold_correct += label == gold
    feedback = []
    counts: Counter = Counter()
    for review, label, cons_label, reviewer in session.exec(
        select(FrameReview, Vote.label, Consensus.label, User.name)
        .join(Vote, Vote.frame_id == FrameReview.frame_id).join(Consensus, Consensus.frame_id == FrameReview.frame_id)
        .join(User, User.id == FrameReview.reviewer_id, isouter=True)
        .where(Vote.user_id == user_id, FrameReview.project_id == project_id).order_by(FrameReview.at.desc())
    ).all():
        counts[review.decision] += 1
        if len(feedback) < 100:
            feedback.append({"frame_id": review.frame_id, "image_url": _image_url(review.frame_id),
                             "decision": review.decision, "comment": review.comment, "reviewer": reviewer,
                             "at": review.at.isoformat(), "my_label": label, "consensus": cons_label})
    return {
        "resolved_voted": total,
        "agreement_with_consensus": round(agree / total, 4) if total else None,
        "gold": {"votes": gold_votes, "correct": gold_correct,
                 "accuracy": round(gold_correct / gold_votes, 4) if gold_votes else None},
        "reviews": {"accepted": counts["accepted"], "rejected": counts["rejected"]},
        "feedback": feedback,
    }
