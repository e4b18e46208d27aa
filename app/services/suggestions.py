"""Machine suggestions: a classifier artifact (a project's suggester) labels every frame, with its confidence.

Rules:
- a suggestion is stored in its own table (app.models.suggestion), never as a vote: it takes no slot, never
  counts towards k, never enters a consensus, a snapshot or an export of votes;
- the suggester is an artifact whose classes are exactly the project's letters (order may differ); attaching
  one, choosing when annotators see it and the queue order are a researcher's (the API checks the role);
- annotators see a frame's suggestion before their vote (`display` "before"), only on frames they have voted
  ("after": no anchoring), or never ("hidden"); researchers read every suggestion through the API;
- the active-learning queue orders (`uncertainty`, `margin`) serve frames by the stored `uncertainty` column,
  which follows the order chosen (1 - top probability, or 1 - the margin between the top two);
- the `disagreement` order (query by committee) serves them by the stored `disagreement` column: how much the
  networks of the suggester's committee disagree on the frame (the mean KL of each to their mean). Only an
  artifact trained with a committee has one (the retrain job trains `committee` CNNs on one snapshot); so the
  order is refused unless the project's retrain trains a committee or its artifact has one, and frames without
  a disagreement (an artifact without a committee, the difficulty labels) are served breadth-first, as frames
  without a suggestion are;
- the rows keep a `source` ("artifact", or "difficulty": the policy's difficulty labels, imported by
  app.services.difficulty_suggestions) and the artifact they came from, so a newer artifact replaces them in one
  transaction; a project has one suggester at a time: making one source the suggester removes the other's rows.
"""

from __future__ import annotations

import csv
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import bindparam, delete, func, update
from sqlmodel import Session, select

from app.core.config import Settings
from app.core.db import Database
from app.core.files import atomic_path
from app.core.prepared import Prepared
from app.models import (
    UNSURE,
    Artifact,
    Consensus,
    ConsensusStatus,
    Episode,
    Frame,
    Job,
    Project,
    QueueOrder,
    Suggester,
    Suggestion,
    SuggestionDisplay,
    SuggestionSource,
    utcnow,
)
from app.services import images
from app.services.artifacts import ARTIFACT_ID_RE, ArtifactDamaged, artifact_folder
from app.services.errors import Invalid
from app.services.labels import letters
from app.services.projects import get_project
from classifiers.artifact import ArtifactError, committee_files, read_manifest
from classifiers.uncertainty import disagreement, predict_in_batches, score

RETRAIN_EVERY_MAX = 100_000
RETRAIN_EPOCHS_MAX = 1000
COMMITTEE_MAX = 5  # CNNs per retrain (classifiers.training allows more; each one costs a training)
_UNSET: Any = object()


def stored_suggester(session: Session, project: Project) -> Suggester | None:
    """The project's stored suggester row, read once per transaction: the queue asks for it on every `next`
    (its order, then the display rule), and the identity map does not remember a row that is not there."""
    seen = session.info.setdefault("suggester", {})
    if project.id not in seen:
        seen[project.id] = session.get(Suggester, project.id)
    return seen[project.id]


@dataclass(frozen=True)
class QueueSetting:
    """What the queue and the labelling page read of a project's suggester on every `next`."""

    source: str
    display: str
    queue_order: str


_QUEUE_SETTING = Prepared(
    select(Suggester.__table__.c.source, Suggester.__table__.c.display, Suggester.__table__.c.queue_order).where(
        Suggester.__table__.c.project_id == bindparam("project"))
)


def queue_setting(session: Session, project_id: int) -> QueueSetting | None:
    """The stored suggester's source, display and queue order (None: no suggester set), read once per
    transaction with one plain statement: loading the ORM row, or building the defaults, costs more than `next`'s
    own queries."""
    seen = session.info.setdefault("queue_setting", {})
    if project_id not in seen:
        row = _QUEUE_SETTING.run(session, {"project": project_id}).first()
        seen[project_id] = QueueSetting(*row) if row is not None else None
    return seen[project_id]


def get_suggester(session: Session, project: Project) -> Suggester:
    """The project's suggester settings (defaults, not stored, when nobody set them)."""
    row = stored_suggester(session, project)
    return row if row is not None else Suggester(project_id=project.id)


def measure(order: str) -> str:
    """The uncertainty measure a queue order sorts on (breadth-first keeps "uncertainty" for the stats)."""
    return "margin" if order == QueueOrder.margin.value else "uncertainty"


def _uncertainty(confidence: float, margin: float, order: str) -> float:
    return round(1.0 - (margin if measure(order) == "margin" else confidence), 6)


def resolved_count(session: Session, project_id: int) -> int:
    """Consensus labels of the project now (the covering index ix_consensus_project_status counts them)."""
    return int(session.exec(select(func.count()).select_from(Consensus).where(
        Consensus.project_id == project_id, Consensus.status == ConsensusStatus.resolved.value)).one())


def use_source(session: Session, row: Suggester, source: str) -> None:
    """Make `source` the project's suggester (one at a time): the other sources' suggestions are removed, and
    the difficulty file's description goes when another source takes over."""
    session.execute(delete(Suggestion).where(Suggestion.project_id == row.project_id, Suggestion.source != source))
    row.source = source
    if source != SuggestionSource.difficulty.value:
        row.difficulty = None


# ------------------------------------------------------------------------------------------- settings


def check_artifact(db: Database, settings: Settings, session: Session, project: Project, artifact_id: str) -> Artifact:
    """An artifact may suggest for a project when it exists, is intact and names exactly the project's letters."""
    if not ARTIFACT_ID_RE.match(artifact_id or ""):
        raise Invalid(f"artifact: {artifact_id!r} is not an artifact id (art-<16 hex>)")
    row = session.get(Artifact, artifact_id)
    if row is None:
        raise Invalid(f"artifact: no artifact {artifact_id!r}")
    want = letters(project)
    if sorted(row.classes) != sorted(want):
        raise Invalid(f"artifact: {artifact_id} labels {' '.join(row.classes)}, but project {project.name!r} "
                      f"labels {' '.join(want)}: a suggester must name exactly the project's labels")
    folder = artifact_folder(db, settings, artifact_id)
    try:
        read_manifest(folder)
    except ArtifactError as exc:
        raise ArtifactDamaged(str(exc).replace(str(folder), f"artifact {artifact_id}")) from None
    return row


def update_suggester(
    db: Database, settings: Settings, project_name: str, user_id: int | None, *, artifact: str | None = _UNSET,
    display: str | None = None, queue_order: str | None = None, retrain_every: int | None = _UNSET,
    retrain_epochs: int | None = None, committee: int | None = None,
) -> tuple[Suggester, bool]:
    """Change a project's suggester settings in one transaction; returns (row, whether the artifact changed:
    the caller then computes its suggestions). `artifact` None detaches it and removes its suggestions."""
    if display is not None and display not in {d.value for d in SuggestionDisplay}:
        raise Invalid(f"display: {display!r} is not one of {', '.join(d.value for d in SuggestionDisplay)}")
    if queue_order is not None and queue_order not in {o.value for o in QueueOrder}:
        raise Invalid(f"queue_order: {queue_order!r} is not one of {', '.join(o.value for o in QueueOrder)}")
    if retrain_every is not _UNSET and retrain_every is not None and not 1 <= retrain_every <= RETRAIN_EVERY_MAX:
        raise Invalid(f"retrain_every: from 1 to {RETRAIN_EVERY_MAX} new consensus labels, or null (never)")
    if retrain_epochs is not None and not 1 <= retrain_epochs <= RETRAIN_EPOCHS_MAX:
        raise Invalid(f"retrain_epochs: from 1 to {RETRAIN_EPOCHS_MAX}")
    if committee is not None and not 1 <= committee <= COMMITTEE_MAX:
        raise Invalid(f"committee: from 1 (the suggester alone) to {COMMITTEE_MAX} CNNs per retrain")

    def tx(session: Session) -> tuple[Suggester, bool]:
        project = get_project(session, project_name)
        row = session.get(Suggester, project.id)
        if row is None:
            row = Suggester(project_id=project.id, retrain_base=resolved_count(session, project.id))
        changed = False
        if artifact is not _UNSET:
            if artifact is not None:
                check_artifact(db, settings, session, project, artifact)
                use_source(session, row, SuggestionSource.artifact.value)
            changed = artifact != row.artifact_id
            row.artifact_id = artifact
            if artifact is None:
                session.execute(delete(Suggestion).where(Suggestion.project_id == project.id,
                                                         Suggestion.source == SuggestionSource.artifact.value))
                row.computed_at = None
        if display is not None:
            row.display = display
        if queue_order is not None and queue_order != row.queue_order:
            row.queue_order = queue_order
            _reorder(session, project.id, queue_order)
        if retrain_every is not _UNSET:
            if retrain_every is not None and row.retrain_every is None:
                row.retrain_base = resolved_count(session, project.id)  # count from now on
            row.retrain_every = retrain_every
        if retrain_epochs is not None:
            row.retrain_epochs = retrain_epochs
        if committee is not None:
            row.committee = committee
        _check_disagreement(session, row, "committee" if committee is not None and queue_order is None else
                            "artifact" if artifact is not _UNSET and queue_order is None else "queue_order")
        row.updated_by, row.updated_at = user_id, utcnow()
        session.add(row)
        session.flush()
        return row, changed

    return db.run_write(tx)


def has_committee(session: Session, artifact_id: str | None) -> bool:
    """Whether the artifact was trained with a committee (its registry summary says how many networks)."""
    art = session.get(Artifact, artifact_id) if artifact_id else None
    return art is not None and int(art.metrics.get("committee") or 1) > 1


def _check_disagreement(session: Session, row: Suggester, field: str) -> None:
    """The disagreement order needs a committee's disagreement: the project's retrain trains one, or the
    attached artifact has one. Otherwise it would silently serve breadth-first for ever."""
    if row.queue_order != QueueOrder.disagreement.value or row.committee > 1 or has_committee(session, row.artifact_id):
        return
    raise Invalid(f"{field}: the disagreement order ranks frames by how much a committee of CNNs disagrees on "
                  "them, and this project has none: set committee to 2 or more (each retrain then trains that "
                  "many CNNs on one snapshot) or attach an artifact trained with a committee")


def _reorder(session: Session, project_id: int, order: str) -> None:
    """The stored uncertainty follows the queue order's measure (one UPDATE, no model run)."""
    value = (1.0 - Suggestion.margin) if measure(order) == "margin" else (1.0 - Suggestion.confidence)
    session.execute(update(Suggestion).where(Suggestion.project_id == project_id).values(uncertainty=value))


def suggester_dict(session: Session, project: Project) -> dict[str, Any]:
    row = get_suggester(session, project)
    art = session.get(Artifact, row.artifact_id) if row.artifact_id else None
    n, disputed = session.exec(select(func.count(), func.count(Suggestion.disagreement)).where(
        Suggestion.project_id == project.id, Suggestion.source == row.source)).one()
    resolved = resolved_count(session, project.id)

    def job(job_id: int | None) -> dict[str, Any] | None:
        j = session.get(Job, job_id) if job_id else None
        return None if j is None else {"id": j.id, "kind": j.kind, "status": j.status, "progress": j.progress,
                                       "message": j.message, "error": j.error}

    return {
        "project": project.name,
        "source": row.source,
        "artifact": None if art is None else {"id": art.id, "name": art.name, "kind": art.kind,
                                               "classes": art.classes, "accuracy": art.metrics.get("accuracy"),
                                               "committee": int(art.metrics.get("committee") or 1)},
        "display": row.display,
        "queue_order": row.queue_order,
        "suggestions": int(n),
        "with_disagreement": int(disputed),
        "committee": row.committee,
        "frames": int(session.exec(select(func.count()).select_from(Frame).where(Frame.project_id == project.id)).one()),
        "computed_at": row.computed_at.isoformat() if row.computed_at else None,
        "retrain_every": row.retrain_every,
        "retrain_epochs": row.retrain_epochs,
        "consensus_labels": resolved,
        "new_since_retrain": max(0, resolved - row.retrain_base),
        "retrain_job": job(row.retrain_job_id),
        "suggest_job": job(row.suggest_job_id),
        "message": row.message,
        "difficulty": row.difficulty if row.source == SuggestionSource.difficulty.value else None,
    }


# ------------------------------------------------------------------------------------------- computing


def compute_suggestions(
    db: Database, settings: Settings, project_name: str, artifact_id: str, *,
    progress: Callable[[float, str], None] | None = None, should_stop: Callable[[], bool] | None = None,
    batch: int = 256,
) -> dict[str, Any]:
    """Run the artifact over every frame of the project and replace the project's artifact suggestions with its
    answers (and its committee's disagreement, when it has a committee), in one transaction. Nothing is written
    when the project's suggester changed meanwhile."""
    with db.read() as session:
        project = get_project(session, project_name)
        check_artifact(db, settings, session, project, artifact_id)
        frames = session.exec(select(Frame.id, Frame.image_hash, Frame.image_ext)
                              .where(Frame.project_id == project.id).order_by(Frame.seq)).all()
        order = get_suggester(session, project).queue_order
    predict, classes, members = _predictor(artifact_folder(db, settings, artifact_id))
    total = len(frames)

    def on_batch(done: int) -> None:
        if should_stop is not None and should_stop():
            raise InterruptedError("stopped while computing suggestions")
        if progress is not None:
            progress(0.95 * done / max(total, 1), f"{done} of {total} frames")

    probs = predict_in_batches(predict, (images.load_image(settings.frames_dir, h, ext) for _fid, h, ext in frames),
                               batch=batch, on_batch=on_batch).reshape(total, members, len(classes))
    scored = score(probs[:, 0], classes) if total else []
    disputed = [round(float(d), 6) for d in disagreement(probs.transpose(1, 0, 2))] if members > 1 else [None] * total
    now = utcnow()
    rows = [
        {"frame_id": fid, "source": SuggestionSource.artifact.value, "project_id": project.id, "label": s.label,
         "confidence": s.confidence, "margin": s.margin, "uncertainty": _uncertainty(s.confidence, s.margin, order),
         "disagreement": d, "probs": s.probs, "artifact_id": artifact_id, "created_at": now}
        for (fid, _h, _e), s, d in zip(frames, scored, disputed, strict=True)
    ]

    def tx(session: Session) -> bool:
        row = session.get(Suggester, project.id)
        if row is None or row.artifact_id != artifact_id:
            return False
        use_source(session, row, SuggestionSource.artifact.value)  # a retrained artifact takes over
        session.execute(delete(Suggestion).where(Suggestion.project_id == project.id,
                                                 Suggestion.source == SuggestionSource.artifact.value))
        if rows:
            session.execute(Suggestion.__table__.insert(), rows)
        row.computed_at = now
        row.message = f"suggestions of {artifact_id} for {len(rows)} frames"
        session.add(row)
        return True

    written = db.run_write(tx)
    labels = Counter(r["label"] for r in rows)
    return {"project": project.name, "artifact": artifact_id, "frames": len(rows), "written": written,
            "by_label": dict(sorted(labels.items())),
            "mean_confidence": round(sum(r["confidence"] for r in rows) / len(rows), 4) if rows else None}


def _predictor(folder: Path) -> tuple[Callable[[list[np.ndarray]], np.ndarray], list[str], int]:
    """(predict: a batch -> (B, M x C) probabilities of the artifact's M networks, its own first; its classes;
    M). M is 1 for an artifact without a committee."""
    from classifiers.artifact import load_artifact  # torch: only where suggestions are computed

    if committee_files(read_manifest(folder, verify=False)):
        from classifiers.cnn import load_committee

        nets = list(load_committee(folder))
    else:
        nets = [load_artifact(folder)]

    def predict(batch: list[np.ndarray]) -> np.ndarray:
        return np.concatenate([np.asarray(net.predict(batch)) for net in nets], axis=1)

    return predict, list(nets[0].classes), len(nets)


# ------------------------------------------------------------------------------------------- reading


def suggestion_dict(row: Suggestion) -> dict[str, Any]:
    return _suggestion_fields(row.label, row.confidence, row.margin, row.source, row.artifact_id)


def _suggestion_fields(label: str, confidence: float, margin: float, source: str, artifact_id: str | None,
                       ) -> dict[str, Any]:
    return {"label": label, "confidence": confidence, "margin": margin, "source": source,
            "artifact_id": artifact_id, "machine": True}


_sugg_t = Suggestion.__table__
_ONE = Prepared(
    select(_sugg_t.c.label, _sugg_t.c.confidence, _sugg_t.c.margin, _sugg_t.c.source, _sugg_t.c.artifact_id).where(
        _sugg_t.c.frame_id == bindparam("frame"), _sugg_t.c.source == bindparam("source"))
)


def for_annotator(session: Session, project: Project, frame_id: int, my_vote: str | None,
                  ) -> tuple[dict[str, Any] | None, bool]:
    """(the frame's suggestion as the labelling page may show it to this annotator, or None; whether one is
    waiting to be shown after the vote). The label itself never reaches an annotator before their vote unless
    the project shows suggestions before votes."""
    setting = queue_setting(session, project.id)
    if setting is None or setting.display == SuggestionDisplay.hidden.value:
        return None, False
    row = _ONE.run(session, {"frame": frame_id, "source": setting.source}).first()
    if row is None:
        return None, False
    if setting.display == SuggestionDisplay.after.value and my_vote is None:
        return None, True
    return {**_suggestion_fields(*row), "display": setting.display}, False


def list_suggestions(db: Database, project_name: str, *, limit: int = 500, order: str = "uncertainty",
                     ) -> dict[str, Any]:
    """A researcher's view: the project's suggestions, most uncertain first, most disputed by the committee
    first (frames without a disagreement last), or in frame order."""
    with db.read() as session:
        project = get_project(session, project_name)
        setting = get_suggester(session, project)
        q = (select(Suggestion, Frame.seq, Consensus.label, Consensus.status)
             .join(Frame, Frame.id == Suggestion.frame_id)
             .join(Consensus, Consensus.frame_id == Suggestion.frame_id, isouter=True)
             .where(Suggestion.project_id == project.id, Suggestion.source == setting.source))
        if order == "uncertainty":
            q = q.order_by(Suggestion.uncertainty.desc(), Frame.seq)
        elif order == "disagreement":
            q = q.order_by(Suggestion.disagreement.is_(None), Suggestion.disagreement.desc(), Frame.seq)
        else:
            q = q.order_by(Frame.seq)
        rows = session.exec(q.limit(max(1, min(limit, 5000)))).all()
    return {"project": project.name, "source": setting.source, "suggestions": [
        {"frame_id": s.frame_id, **suggestion_dict(s), "uncertainty": s.uncertainty,
         "disagreement": s.disagreement, "probs": s.probs,
         "consensus": label if status == ConsensusStatus.resolved.value else None}
        for s, _seq, label, status in rows]}


TABLE_ORDERS = ("uncertainty", "margin", "frame")


def suggestion_table(db: Database, project_name: str, *, limit: int | None = None, order: str = "uncertainty",
                     ) -> dict[str, Any]:
    """The suggestions of the project's suggester with each frame's episode, step, votes and consensus (the
    CLI's table and CSV): "uncertainty" lowest confidence first, "margin" smallest margin first, or frame order.
    Read in one transaction, whatever the queue order stores in `uncertainty`."""
    if order not in TABLE_ORDERS:
        raise Invalid(f"order: {order!r} is not one of {', '.join(TABLE_ORDERS)}")
    if limit is not None and limit < 1:
        raise Invalid(f"limit: at least 1, got {limit}")
    with db.read() as session:
        project = get_project(session, project_name)
        setting = get_suggester(session, project)
        q = (select(Suggestion, Episode.name, Frame.index, Frame.n_votes, Frame.k_override, Consensus.label,
                    Consensus.status)
             .join(Frame, Frame.id == Suggestion.frame_id)
             .join(Episode, Episode.id == Frame.episode_id)
             .join(Consensus, Consensus.frame_id == Suggestion.frame_id, isouter=True)
             .where(Suggestion.project_id == project.id, Suggestion.source == setting.source))
        first = {"uncertainty": Suggestion.confidence, "margin": Suggestion.margin}.get(order)
        q = q.order_by(first, Frame.seq) if first is not None else q.order_by(Frame.seq)
        rows = session.exec(q if limit is None else q.limit(limit)).all()
        state = suggester_dict(session, project)
    return {**state, "letters": letters(project), "k": project.k, "order": order, "rows": [
        {"frame_id": s.frame_id, "episode": episode, "step": index, "label": s.label, "confidence": s.confidence,
         "margin": s.margin, "probs": s.probs, "source": s.source, "artifact_id": s.artifact_id,
         "votes": n_votes, "k": k_override if k_override is not None else project.k,
         "consensus_status": status, "consensus": label if status == ConsensusStatus.resolved.value else None}
        for s, episode, index, n_votes, k_override, label, status in rows]}


def export_suggestions(db: Database, project_name: str, path: Path) -> dict[str, Any]:
    """Every suggestion of the project's suggester as CSV (frame order, one p_<letter> column per label), written
    to a temporary name and renamed. Returns the table's header (`suggestion_table` without its rows) and rows."""
    table = suggestion_table(db, project_name, order="frame")
    fields = ["frame_id", "episode", "step", "source", "artifact_id", "label", "confidence", "margin",
              *(f"p_{x}" for x in table["letters"]), "votes", "k", "consensus_status", "consensus"]
    with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        for r in table["rows"]:
            probs = {f"p_{x}": r["probs"].get(x, "") for x in table["letters"]}
            writer.writerow({**r, **probs, "artifact_id": r["artifact_id"] or ""})
    return {**table, "path": str(path), "count": len(table["rows"])}


def _share(pairs: list[tuple[str, str]]) -> float | None:
    return round(sum(a == b for a, b in pairs) / len(pairs), 4) if pairs else None


def agreement_report(db: Database, project: Project, votes: list[Any], info: dict[int, Any],
                     user_names: dict[int, str]) -> dict[str, Any]:
    """Annotator vs suggester (per annotator: their label votes on frames with a suggestion that equal it) and
    suggester vs consensus (resolved frames) and vs the oracle phase. `votes`: (frame, user, label, mode);
    `info`: frame -> (episode, index, phase, status, consensus label), as the agreement report reads them."""
    with db.read() as session:
        setting = get_suggester(session, project)
        sugg = dict(session.exec(select(Suggestion.frame_id, Suggestion.label).where(
            Suggestion.project_id == project.id, Suggestion.source == setting.source)).all())
    per_user: dict[int, Counter] = defaultdict(Counter)
    for fid, uid, label, _mode in votes:
        if fid in sugg and label != UNSURE:
            per_user[uid]["n"] += 1
            per_user[uid]["agree"] += label == sugg[fid]
    cons = [(sugg[fid], v[4]) for fid, v in info.items() if fid in sugg and v[3] == ConsensusStatus.resolved.value
            and v[4] is not None]
    # only oracle phases the project can name: an L/H suggester has nothing to say about the phase letters
    named = set(letters(project))
    oracle = [(sugg[fid], v[2]) for fid, v in info.items() if fid in sugg and v[2] in named]
    return {
        "source": setting.source,
        "artifact_id": setting.artifact_id,
        "display": setting.display,  # "before": annotators saw it first, so their agreement with it is anchored
        "frames_with_suggestion": len(sugg),
        "vs_consensus": _share(cons),
        "vs_consensus_frames": len(cons),
        "vs_oracle": _share(oracle),
        "annotators": [
            {"user": user_names.get(uid, str(uid)), "votes": c["n"], "agreement": round(c["agree"] / c["n"], 4)}
            for uid, c in sorted(per_user.items(), key=lambda kv: user_names.get(kv[0], ""))
        ],
    }


# ------------------------------------------------------------------------------------------- active learning


def retrain_due(session: Session, project: Project) -> int | None:
    """The consensus-label count when the project is due a retrain (every N new labels, none running), else None."""
    row = session.get(Suggester, project.id)
    if row is None or row.retrain_every is None or row.retrain_job_id is not None:
        return None
    now = resolved_count(session, project.id)
    return now if now - row.retrain_base >= row.retrain_every else None


def claim_retrain(db: Database, project_id: int, base: int | None) -> bool:
    """Move the retrain base to the current count, once: of two callers that saw the same due count, one wins
    (a compare-and-set on the row), so one retrain is submitted. `base` None: a researcher asked, no check."""

    def tx(session: Session) -> bool:
        row = session.get(Suggester, project_id)
        if row is None:
            row = Suggester(project_id=project_id)
        count = resolved_count(session, project_id)
        if base is not None and (row.retrain_job_id is not None or count != base):
            return False
        row.retrain_base = count
        session.add(row)
        return True

    return db.run_write(tx)


def set_state(db: Database, project_id: int, **values: Any) -> None:
    """Record active-learning state (retrain_job_id, suggest_job_id, artifact_id, message) in one transaction."""

    def tx(session: Session) -> None:
        row = session.get(Suggester, project_id) or Suggester(project_id=project_id)
        for name, value in values.items():
            setattr(row, name, value)
        if "message" in values:
            row.message = str(values["message"])[:500]
        session.add(row)

    db.run_write(tx)


def retrain_mapping(project: Project) -> dict[str, str]:
    """label -> triple for a retrained CNN: the paper's triple where the letter is one of the paper's, else the
    largest budget of the paper's mapping (a safe default for a label the paper does not name)."""
    from policy.triple import PAPER_MAPPING

    return {x: PAPER_MAPPING.get(x, PAPER_MAPPING["C"]) for x in letters(project)}
