"""Projects: a name (the URL id), a label set, an overlap k, the consensus rule, guidelines, who may label.

Settings rules (each change is one transaction; bad values are 4xx with a message):
- the letters of the label set (and their order) are fixed once the project has votes; names, descriptions and
  example frames can change any time; examples are frames of the project (at most MAX_EXAMPLES a label);
- k and who may label: k may not exceed the number of annotators who may label (app.services.stuck's
  "project's annotators"); a changed k adds or frees vote slots;
- a changed k or consensus rule recomputes every frame's consensus in the same transaction;
- guidelines and descriptions are markdown without HTML: a tag or a javascript:/data: link is refused.
"""

from __future__ import annotations

import re
from typing import Any

from sqlalchemy import bindparam, delete, func, update
from sqlmodel import Session, select

from app.core.db import Database
from app.models import Consensus, ConsensusStatus, Episode, Frame, FrameSlot, Lease, Project, User, Vote
from app.services.consensus import Rule, describe_rule
from app.services.errors import Conflict, Invalid, NotFound
from app.services.labels import letters
from app.services.project_reads import PROJECT_NAME_RE
from app.services.stuck import project_annotators
from app.services.votes import effective_k, recompute_consensus_in

MAX_K = 16

# The paper's six difficulty categories, with the descriptions of its appendix "Difficulty Categories".
DEFAULT_LABELS: list[dict[str, str]] = [
    {
        "letter": "I",
        "name": "Initial",
        "description": "The robot is positioned away from targets and objects, performing gross positioning "
        "movements in free space. No precise control is needed.",
    },
    {
        "letter": "N",
        "name": "Near",
        "description": "The robot is approaching within approximately 10cm of a target object but has not yet "
        "initiated contact or grasping. Some care in motion planning is required.",
    },
    {
        "letter": "G",
        "name": "Grabbing",
        "description": "The robot is in the process of grasping an object, or has grasped an object and is moving "
        "it to a new location. Moderate precision is required.",
    },
    {
        "letter": "S",
        "name": "Stochastic",
        "description": "The robot is attempting a precise placement or alignment task that requires controlled "
        "variability (e.g., inserting a tool, threading a needle). High precision with some exploration is "
        "needed.",
    },
    {
        "letter": "C",
        "name": "Continuous",
        "description": "The robot is pushing or manipulating an object without grasping, requiring continuous fine "
        "control with millimeter precision (e.g., pushing a block along a specific path).",
    },
    {
        "letter": "E",
        "name": "End",
        "description": "Task objectives have been achieved, and the robot is in a terminal state or moving away "
        "from completed objectives.",
    },
]


def check_project_name(name: str) -> str:
    if not PROJECT_NAME_RE.match(name or ""):
        raise Invalid(
            f"project: {name!r} must be 1-64 lower-case letters, digits, '_' or '-', starting with a letter or digit"
        )
    return name


GUIDELINES_MAX = 20_000
DESCRIPTION_MAX = 2000
MAX_EXAMPLES = 8
LABELLERS_MAX = 500
# An HTML tag or comment, and the link schemes a browser would run: refused in markdown (pages render text only,
# never HTML, so this is the second line of defence and a clear message for the writer).
_HTML_RE = re.compile(r"<\s*/?\s*[A-Za-z!?][^>]*>|<!--")
_BAD_LINK_RE = re.compile(r"\]\(\s*(javascript|data|vbscript)\s*:", re.IGNORECASE)


def check_markdown(text: str, field: str, limit: int) -> str:
    value = str(text or "")
    if len(value) > limit:
        raise Invalid(f"{field}: at most {limit} characters, not {len(value)}")
    if (match := _HTML_RE.search(value)) is not None:
        raise Invalid(f"{field}: HTML is not allowed ({match.group(0)[:40]!r}); write markdown")
    if _BAD_LINK_RE.search(value):
        raise Invalid(f"{field}: links may only be http(s) or relative, not javascript:, data: or vbscript:")
    return value


def check_rule(rule: str, min_share: float) -> tuple[str, float]:
    if rule not in (Rule.majority.value, Rule.plurality.value):
        raise Invalid(f"consensus.rule: {rule!r} is not 'majority' (strict) or 'plurality'")
    if not isinstance(min_share, int | float) or not 0.0 <= float(min_share) <= 1.0:
        raise Invalid(f"consensus.min_share: a share from 0 to 1, not {min_share!r}")
    return rule, float(min_share) if rule == Rule.plurality.value else 0.0


def check_labels(labels: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Letters: one upper-case letter or digit each, unique, never "unsure"; descriptions markdown without HTML;
    examples a list of frame ids (checked against the project by update_project)."""
    if not labels:
        raise Invalid("labels: a project needs at least one label")
    seen: set[str] = set()
    out = []
    for i, item in enumerate(labels):
        letter = str(item.get("letter", "")).strip()
        if not re.fullmatch(r"[A-Z0-9]", letter):
            raise Invalid(f"labels[{i}].letter: {letter!r} must be one upper-case letter or digit")
        if letter in seen:
            raise Invalid(f"labels[{i}].letter: {letter!r} appears twice")
        seen.add(letter)
        examples = item.get("examples") or []
        if not isinstance(examples, list) or len(examples) > MAX_EXAMPLES or not all(
                isinstance(x, int) and not isinstance(x, bool) for x in examples):
            raise Invalid(f"labels[{i}].examples: at most {MAX_EXAMPLES} frame ids")
        out.append(
            {
                "letter": letter,
                "name": str(item.get("name") or letter)[:64],
                "description": check_markdown(item.get("description") or "", f"labels[{i}].description",
                                              DESCRIPTION_MAX),
            }
        )
        if "examples" in item:  # left out: a change keeps the label's examples (update_project)
            out[-1]["examples"] = list(dict.fromkeys(examples))
    return out


def check_k(k: int) -> int:
    if not isinstance(k, int) or not 1 <= k <= MAX_K:
        raise Invalid(f"k: must be a whole number from 1 to {MAX_K}, not {k!r}")
    return k


_BY_NAME = select(Project).where(Project.name == bindparam("name"))


def get_project(session: Session, name: str) -> Project:
    # Only a well-formed name reaches the query; anything else (e.g. "../x") is simply unknown.
    project = session.exec(_BY_NAME, params={"name": name}).first() if PROJECT_NAME_RE.match(name or "") else None
    if project is None:
        raise NotFound(f"no project named {name!r}")
    return project


def create_project(
    db: Database,
    name: str,
    *,
    title: str = "",
    description: str = "",
    labels: list[dict[str, Any]] | None = None,
    k: int = 3,
    created_by: int | None = None,
    exist_ok: bool = False,
    guidelines: str = "",
) -> Project:
    check_project_name(name)
    label_set = check_labels(labels) if labels is not None else [dict(x) for x in DEFAULT_LABELS]
    check_k(k)
    check_markdown(guidelines, "guidelines", GUIDELINES_MAX)
    if any(x.get("examples") for x in label_set):
        raise Invalid("labels: a new project has no frames yet, so no examples")

    def tx(session: Session) -> Project:
        existing = session.exec(select(Project).where(Project.name == name)).first()
        if existing is not None:
            if exist_ok:
                return existing
            raise Conflict(f"a project named {name!r} exists already")
        project = Project(
            name=name, title=title or name, description=description, labels=label_set, k=k, created_by=created_by,
            guidelines=guidelines,
        )
        session.add(project)
        session.flush()
        return project

    return db.run_write(tx)


_UNSET: Any = object()


def update_project(
    db: Database,
    name: str,
    *,
    title: str | None = None,
    description: str | None = None,
    labels: list[dict[str, Any]] | None = None,
    k: int | None = None,
    consensus_rule: str | None = None,
    min_share: float | None = None,
    guidelines: str | None = None,
    labellers: list[str] | None = _UNSET,
) -> Project:
    """Change a project's settings (rules in the module docstring), in one transaction: k and the vote slots,
    the rule and the consensus never disagree. `labellers`: names of the accounts that may label, or None for
    every account; left out, unchanged."""
    new_labels = check_labels(labels) if labels is not None else None
    if k is not None:
        check_k(k)
    if guidelines is not None:
        check_markdown(guidelines, "guidelines", GUIDELINES_MAX)
    if labellers is not _UNSET and labellers is not None and len(labellers) > LABELLERS_MAX:
        raise Invalid(f"labellers: at most {LABELLERS_MAX} accounts")

    def tx(session: Session) -> Project:
        project = get_project(session, name)
        if title is not None:
            project.title = title[:200]
        if description is not None:
            project.description = description
        if guidelines is not None:
            project.guidelines = guidelines
        if new_labels is not None:
            _check_label_change(session, project, new_labels)
            project.labels = new_labels
        if labellers is not _UNSET:
            project.labellers = None if labellers is None else _account_ids(session, labellers)
        if k is not None or labellers is not _UNSET:
            _check_enough_annotators(session, project, project.k if k is None else k)
        rule_changed = False
        if consensus_rule is not None or min_share is not None:
            rule, share = check_rule(consensus_rule or project.consensus_rule,
                                     project.min_share if min_share is None else min_share)
            rule_changed = (rule, share) != (project.consensus_rule, project.min_share)
            project.consensus_rule, project.min_share = rule, share
        k_changed = k is not None and k != project.k
        if k_changed:
            _resize_slots(session, project, k)
            project.k = k
        session.add(project)
        if k_changed or rule_changed:
            session.flush()
            recompute_consensus_in(session, project)
        return project

    return db.run_write(tx)


def _check_label_change(session: Session, project: Project, new_labels: list[dict[str, Any]]) -> None:
    """Letters (and their order) only before the first vote; example frames must be the project's; a label
    given without examples keeps the ones it had."""
    before = {x["letter"]: x.get("examples") or [] for x in project.labels}
    for x in new_labels:
        x.setdefault("examples", before.get(x["letter"], []))
    if [x["letter"] for x in new_labels] != letters(project):
        has_votes = session.exec(
            select(Vote.id).join(Frame, Frame.id == Vote.frame_id).where(Frame.project_id == project.id).limit(1)
        ).first()
        if has_votes is not None:
            raise Conflict("labels: the project has votes, so its letters cannot change any more (names, "
                           "descriptions and examples can)")
    wanted = {fid for x in new_labels for fid in x["examples"]}
    if wanted:
        found = set(session.exec(select(Frame.id).where(Frame.id.in_(wanted), Frame.project_id == project.id)).all())
        if missing := sorted(wanted - found):
            raise Invalid(f"labels: example frames {missing[:10]} are not frames of project {project.name!r}")


def _account_ids(session: Session, names: list[str]) -> list[int]:
    rows = {n: (uid, active) for uid, n, active in session.exec(
        select(User.id, User.name, User.is_active).where(User.name.in_(set(names)))).all()}
    if unknown := sorted(set(names) - set(rows)):
        raise Invalid(f"labellers: no account named {', '.join(map(repr, unknown[:10]))}")
    if inactive := sorted(n for n, (_uid, active) in rows.items() if not active):
        raise Invalid(f"labellers: {', '.join(map(repr, inactive[:10]))} is deactivated")
    return sorted({rows[n][0] for n in names})


def _check_enough_annotators(session: Session, project: Project, k: int) -> None:
    """k votes from distinct annotators need at least k annotators who may label here."""
    n = len(project_annotators(session, project))
    if k > n:
        who = "listed as the project's annotators" if project.labellers is not None else "who may label here"
        raise Invalid(f"k: each frame needs {k} votes from distinct annotators, but only {n} active "
                      f"account{'s' if n != 1 else ''} {'are' if n != 1 else 'is'} {who}")


def _resize_slots(session: Session, project: Project, k: int) -> None:
    """Every frame's slot rows follow its own k: the project's, or the lower one a researcher set for it."""
    if k > project.k:
        rows = session.exec(select(Frame.id, Frame.k_override).where(Frame.project_id == project.id)).all()
        for fid, own in rows:
            for slot in range(effective_k(project.k, own), effective_k(k, own)):
                session.add(FrameSlot(frame_id=fid, slot=slot))
        return
    busy = session.exec(
        select(Vote.frame_id)
        .join(Frame, Frame.id == Vote.frame_id)
        .where(Frame.project_id == project.id, Vote.slot >= k)
        .limit(1)
    ).first()
    if busy is not None:
        raise Conflict(f"k: frame {busy} already has more than {k} votes")
    session.execute(delete(Lease).where(Lease.project_id == project.id, Lease.slot >= k))
    session.execute(
        delete(FrameSlot).where(
            FrameSlot.slot >= k, FrameSlot.frame_id.in_(select(Frame.id).where(Frame.project_id == project.id))
        )
    )
    # a frame's own k at or above the new project k lowers nothing any more
    session.execute(
        update(Frame).where(Frame.project_id == project.id, Frame.k_override >= k).values(k_override=None)
    )


def list_projects(db: Database) -> list[Project]:
    with db.read() as session:
        return list(session.exec(select(Project).order_by(Project.name)).all())


def project_counts(session: Session, project: Project) -> dict[str, int]:
    frames = session.exec(select(func.count()).select_from(Frame).where(Frame.project_id == project.id)).one()
    episodes = session.exec(select(func.count()).select_from(Episode).where(Episode.project_id == project.id)).one()
    votes, lowered = session.exec(
        select(func.coalesce(func.sum(Frame.n_votes), 0),
               func.coalesce(func.sum(project.k - Frame.k_override), 0)).where(Frame.project_id == project.id)
    ).one()
    by_status = dict(
        session.exec(
            select(Consensus.status, func.count())
            .where(Consensus.project_id == project.id)
            .group_by(Consensus.status)
        ).all()
    )
    return {
        "episodes": episodes,
        "frames": frames,
        "votes": int(votes),
        "votes_needed": frames * project.k - int(lowered),  # frames with a lowered k need fewer
        "resolved": by_status.get(ConsensusStatus.resolved.value, 0),
        "review": by_status.get(ConsensusStatus.review.value, 0),
        "open": by_status.get(ConsensusStatus.open.value, 0),
    }


def project_dict(project: Project, counts: dict[str, int] | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {
        "name": project.name,
        "title": project.title,
        "description": project.description,
        "labels": [{**x, "examples": x.get("examples") or []} for x in project.labels],
        "k": project.k,
        "consensus": {"rule": project.consensus_rule, "min_share": project.min_share,
                      "text": describe_rule(project.consensus_rule, project.min_share)},
        "guidelines": project.guidelines,
        "labellers": project.labellers,  # account ids, or None: everyone (the API answers names)
        "created_at": project.created_at.isoformat(),
    }
    if counts is not None:
        out["counts"] = counts
    return out
