"""The job kinds: one explicit list, and the lookup that the submit path, the executor and the pages use.

A new kind is a ``JobKind`` constant in a module here (see app.jobs.registry for its parts), added to ``KINDS``
below. Nothing registers itself at import: this list is the whole catalogue, so what a worker runs and what
the web app offers cannot differ by which modules happened to be imported.
"""

from __future__ import annotations

from app.jobs.kinds import classifiers, imports, policy, rollout, suggest
from app.jobs.registry import JobKind
from app.services.errors import NotFound

KINDS: tuple[JobKind, ...] = (
    classifiers.TRAIN_CNN,
    classifiers.TRAIN_RESNET18,
    classifiers.FEWSHOT_VLM,
    classifiers.LORA_VLM,
    imports.IMPORT,
    policy.POLICY_TRAIN,
    rollout.ROLLOUT,
    rollout.CALIBRATE,
    suggest.SUGGEST,
    rollout.ROLLOUT_SHARD,
    rollout.CALIBRATE_SHARD,
)

_BY_NAME: dict[str, JobKind] = {kind.name: kind for kind in KINDS}
if len(_BY_NAME) != len(KINDS):  # two constants with one name: a typo in a new kind, caught at import
    raise RuntimeError(f"job kind names repeat in KINDS: {sorted(k.name for k in KINDS)}")


def get_kind(name: str) -> JobKind:
    kind = _BY_NAME.get(name)
    if kind is None:
        raise NotFound(f"no job kind {name!r} (known: {', '.join(sorted(_BY_NAME))})")
    return kind


def all_kinds() -> list[JobKind]:
    """Every kind, by name."""
    return [_BY_NAME[name] for name in sorted(_BY_NAME)]
