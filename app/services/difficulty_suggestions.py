"""The policy's difficulty labels (the file of `dasip difficulty label`) as a project's suggester.

The file's rows are keyed by episode name (`STORE/epNNNN`, the name `dasip import STORE` gives that episode) and
step (the frame's index in it; docs/runtime.md, "The difficulty signal"). Importing a file:
- matches every row to the project's frame of that episode and index; the others (a step the import did not
  pick, an episode the project lacks) are counted as unmatched. A file measured on another env than the
  project's episodes, or with no row that matches a frame, is refused and nothing is written;
- names each matched row with one of the project's letters through the map: by default L -> L and H -> H (a
  project labelling L and H); a map may key the row's `phase_budget` instead (C+ -> P, C- -> C: a phase project
  with a letter for "pushing where the budget matters"), and rows whose keys it does not name are left out
  (counted as unmapped);
- confidence is the share of the measurement's inference seeds whose own gain agrees with the label (`soft_H`
  for H, `soft_L` for L: each seed is a simulated annotator of the policy); a file labelled by top share has no
  per-seed rule, so its confidence is 1 everywhere. margin = |soft_H - soft_L|, probs = {letter: share};
- makes source "difficulty" the project's suggester in one transaction: a suggester artifact is detached and
  its suggestions go (one suggester at a time), the previous difficulty rows are replaced.
The rows keep the file's label; nothing here is a vote (app.services.suggestions, "Rules").
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Mapping
from typing import Any

from sqlalchemy import delete, func
from sqlmodel import Session, select

from app.core.db import Database
from app.models import (
    Episode,
    Frame,
    Project,
    Suggester,
    Suggestion,
    SuggestionDisplay,
    SuggestionSource,
    utcnow,
)
from app.services.errors import Invalid
from app.services.labels import letters
from app.services.projects import get_project
from app.services.suggestions import measure, resolved_count, use_source
from policy.runtime.difficulty import CLASSES, FORMAT, FORMAT_VERSION

SOURCE = SuggestionSource.difficulty.value
DEFAULT_MAP = {"L": "L", "H": "H"}
ROWS_MAX = 500_000
_KEY = re.compile(r"^(?:[LH]|[A-Z0-9][+-])$")  # a budget label, or a phase_budget such as C+ / C-


def _opposite(key: str) -> str:
    """The key of the other budget label: L <-> H, C+ <-> C-."""
    if key in CLASSES:
        return CLASSES[1 - CLASSES.index(key)]
    return key[0] + ("-" if key[1] == "+" else "+")


def _rows(doc: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    """The document's rows, checked: episode_name, step, label L/H, soft_H in [0, 1], phase_budget optional."""
    if doc.get("format") != FORMAT or doc.get("format_version") != FORMAT_VERSION:
        raise Invalid(f"labels: not a {FORMAT} file of format_version {FORMAT_VERSION} (`dasip difficulty label` "
                      f"writes one; got format {doc.get('format')!r}, version {doc.get('format_version')!r})")
    rows = doc.get("rows")
    if not isinstance(rows, list) or not rows:
        raise Invalid("labels: the file has no rows")
    if len(rows) > ROWS_MAX:
        raise Invalid(f"labels: {len(rows)} rows, at most {ROWS_MAX}")
    seen: set[tuple[str, int]] = set()
    for i, r in enumerate(rows):
        ok = (isinstance(r, Mapping) and isinstance(r.get("episode_name"), str)
              and isinstance(r.get("step"), int) and not isinstance(r.get("step"), bool) and r["step"] >= 0
              and r.get("label") in CLASSES and isinstance(r.get("soft_H"), int | float)
              and 0.0 <= float(r["soft_H"]) <= 1.0
              and (r.get("phase_budget") is None or isinstance(r.get("phase_budget"), str)))
        if not ok:
            raise Invalid(f"labels: row {i} needs episode_name, step (an index from 0), label ({' or '.join(CLASSES)}) "
                          f"and soft_H (a share from 0 to 1)")
        key = (r["episode_name"], r["step"])
        if key in seen:
            raise Invalid(f"labels: {key[0]} step {key[1]} appears twice")
        seen.add(key)
    return rows


def _check_map(project: Project, mapping: Mapping[str, str] | None) -> dict[str, str]:
    chosen = dict(DEFAULT_MAP if mapping is None else mapping)
    have = letters(project)
    if mapping is None and not set(DEFAULT_MAP.values()) <= set(have):
        raise Invalid(f"map: project {project.name!r} labels {' '.join(have)}, the difficulty labels are L and H: "
                      "label L and H in the project, or map the file's keys to its letters (e.g. C+=P,C-=C)")
    if not chosen:
        raise Invalid("map: empty (map L and H, or phase_budget keys such as C+ and C-, to the project's letters)")
    for key, letter in chosen.items():
        if not isinstance(key, str) or not _KEY.match(key):
            raise Invalid(f"map: key {key!r} is neither L / H nor a phase letter with + or - (C+, C-)")
        if letter not in have:
            raise Invalid(f"map: {key} -> {letter!r}, which is not one of the project's letters {' '.join(have)}")
    return chosen


def _suggestion(r: Mapping[str, Any], mapping: Mapping[str, str]) -> tuple[str, float, dict[str, float]] | None:
    """(letter, confidence, probs) of one row through the map, or None when the map names neither of its keys."""
    budget = str(r.get("phase_budget") or "")
    key = budget if budget in mapping else r["label"] if r["label"] in mapping else None
    if key is None:
        return None
    soft_h = float(r["soft_H"])
    confidence = soft_h if r["label"] == "H" else 1.0 - soft_h
    probs: dict[str, float] = {}
    for k, p in ((key, confidence), (_opposite(key), 1.0 - confidence)):
        if k in mapping:
            probs[mapping[k]] = round(probs.get(mapping[k], 0.0) + p, 6)
    return mapping[key], round(confidence, 6), probs


def _match(session: Session, project: Project, rows: list[Mapping[str, Any]], env: str | None
           ) -> tuple[dict[int, Mapping[str, Any]], int]:
    """frame id -> its row, and how many episodes of the file the project has; refuses another env, no match."""
    episodes = {name: (eid, ep_env) for eid, name, ep_env in session.exec(
        select(Episode.id, Episode.name, Episode.env).where(Episode.project_id == project.id)).all()}
    envs = sorted({e for _id, e in episodes.values() if e})
    if env and envs and env not in envs:
        raise Invalid(f"labels: measured on env {env!r}, but project {project.name!r} holds episodes of "
                      f"{', '.join(envs)}: import them into a project of that env")
    frames = {(eid, index): fid for fid, eid, index in session.exec(
        select(Frame.id, Frame.episode_id, Frame.index).where(Frame.project_id == project.id)).all()}
    matched: dict[int, Mapping[str, Any]] = {}
    known: set[str] = set()
    for r in rows:
        ep = episodes.get(r["episode_name"])
        if ep is None:
            continue
        known.add(r["episode_name"])
        if env and ep[1] and ep[1] != env:
            raise Invalid(f"labels: measured on env {env!r}, but episode {r['episode_name']} of project "
                          f"{project.name!r} is of {ep[1]!r}")
        fid = frames.get((ep[0], r["step"]))
        if fid is not None:
            matched[fid] = r
    if not matched:
        names = sorted({r["episode_name"] for r in rows})
        theirs = sorted(episodes)[:2]
        why = (f"its {len(known)} episode(s) are in the project, but none of its steps is one of the project's "
               "frames (measure with the import's --every, or 1)") if known else (
               f"its episodes ({', '.join(names[:2])}{', ...' if len(names) > 2 else ''}) are not the project's "
               f"({', '.join(theirs) or 'none'}{', ...' if len(episodes) > 2 else ''}): import the store the labels "
               f"were measured on into the project first (dasip import STORE --project {project.name})")
        raise Invalid(f"labels: no row matches a frame of project {project.name!r}: {why}")
    return matched, len(known)


def _describe(doc: Mapping[str, Any], file_name: str | None, mapping: Mapping[str, str], counts: Mapping[str, int]
              ) -> dict[str, Any]:
    """What the suggester row keeps of the file (SuggesterPublic.difficulty)."""
    measured = doc.get("measure") if isinstance(doc.get("measure"), Mapping) else {}
    rule = doc.get("rule") if isinstance(doc.get("rule"), Mapping) else {}
    store = doc.get("store") if isinstance(doc.get("store"), Mapping) else {}
    horizon = measured.get("horizon")

    def text(value: Any, n: int = 255) -> str | None:
        return None if value is None else str(value)[:n]

    def number(value: Any) -> float | None:
        return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None

    return {"file": text(file_name), "env": text(doc.get("env"), 64), "store": text(store.get("name")),
            "checkpoint": text(doc.get("checkpoint"), 1000), "cheap": text(measured.get("cheap"), 64),
            "costly": text(measured.get("costly"), 64), "horizon": horizon if isinstance(horizon, int) and not isinstance(horizon, bool) else None,
            "threshold": number(rule.get("threshold")), "share": number(rule.get("share")),
            "map": dict(mapping), **counts, "imported_at": utcnow().isoformat()}


def _check_display(display: str | None) -> None:
    if display is not None and display not in {d.value for d in SuggestionDisplay}:
        raise Invalid(f"display: {display!r} is not one of {', '.join(d.value for d in SuggestionDisplay)}")


def check_import(db: Database, project_name: str, mapping: Mapping[str, str] | None = None,
                 display: str | None = None) -> None:
    """Refuse what `import_difficulty` would refuse before it reads a row (an unknown project, a map or display
    it cannot use), for a caller about to spend minutes measuring the labels it will import."""
    _check_display(display)
    with db.read() as session:
        _check_map(get_project(session, project_name), mapping)


def import_difficulty(db: Database, project_name: str, doc: Mapping[str, Any], *, user_id: int | None,
                      file_name: str | None = None, mapping: Mapping[str, str] | None = None,
                      display: str | None = None) -> dict[str, Any]:
    """Make the labels document (`policy.runtime.difficulty.read_labels`, or the same fields as JSON) the
    project's suggester, in one transaction; returns the counts: rows, matched, unmatched, unmapped, written."""
    rows = _rows(doc)
    _check_display(display)
    env = doc.get("env") if isinstance(doc.get("env"), str) else None

    def tx(session: Session) -> dict[str, Any]:
        project = get_project(session, project_name)
        chosen = _check_map(project, mapping)
        matched, episodes = _match(session, project, rows, env)
        row = session.get(Suggester, project.id)
        if row is None:
            row = Suggester(project_id=project.id, retrain_base=resolved_count(session, project.id))
        by_margin = measure(row.queue_order) == "margin"
        now, out = utcnow(), []
        for fid, r in matched.items():
            named = _suggestion(r, chosen)
            if named is not None:
                letter, conf, probs = named
                margin = round(abs(2 * conf - 1), 6)
                out.append({"frame_id": fid, "source": SOURCE, "project_id": project.id, "label": letter,
                            "confidence": conf, "margin": margin, "uncertainty": round(1 - (margin if by_margin else conf), 6),
                            "probs": probs, "artifact_id": None, "created_at": now})
        if not out:
            raise Invalid(f"map: names none of the {len(matched)} matched rows' keys ({', '.join(sorted(chosen))})")
        use_source(session, row, SOURCE)
        session.execute(delete(Suggestion).where(Suggestion.project_id == project.id, Suggestion.source == SOURCE))
        session.execute(Suggestion.__table__.insert(), out)
        counts = {"rows": len(rows), "episodes": episodes, "matched": len(matched),
                  "unmatched": len(rows) - len(matched), "unmapped": len(matched) - len(out), "written": len(out)}
        row.artifact_id, row.difficulty, row.computed_at = None, _describe(doc, file_name, chosen, counts), now
        row.message = f"difficulty labels of {file_name or 'a file'}: {len(out)} frames"
        if display is not None:
            row.display = display
        row.updated_by, row.updated_at = user_id, now
        session.add(row)
        n_frames = session.exec(select(func.count()).select_from(Frame).where(Frame.project_id == project.id)).one()
        labels = Counter(x["label"] for x in out)
        return {"project": project.name, "file": file_name, "env": env, **counts, "frames": int(n_frames),
                "by_label": dict(sorted(labels.items())),
                "mean_confidence": round(sum(x["confidence"] for x in out) / len(out), 4)}

    return db.run_write(tx)


def remove_difficulty(db: Database, project_name: str, *, user_id: int | None) -> bool:
    """Detach the difficulty labels (their suggestions go); False when they are not the project's suggester."""

    def tx(session: Session) -> bool:
        project = get_project(session, project_name)
        row = session.get(Suggester, project.id)
        if row is None or row.source != SOURCE:
            return False
        use_source(session, row, SuggestionSource.artifact.value)  # the default source (no artifact): rows go
        row.computed_at, row.message = None, "difficulty labels detached"
        row.updated_by, row.updated_at = user_id, utcnow()
        session.add(row)
        return True

    return db.run_write(tx)
