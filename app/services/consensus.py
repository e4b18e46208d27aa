"""How a frame's votes resolve: a pure function, so the stored consensus can always be checked against it.

- fewer than k votes: "open" (no label yet);
- an adjudicated label (a researcher's decision) wins whatever the votes say: "resolved", method "adjudicated";
- else the label with the most votes (the paper's majority vote): "unanimous" when every vote is that label,
  "majority" otherwise;
- a tie for the most votes, or at least as many "unsure" votes as the leading label has: "review".
Soft labels are the vote distribution over the project's letters ("unsure" left out).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from app.models import UNSURE, ConsensusMethod, ConsensusStatus


@dataclass(frozen=True)
class Resolution:
    status: str
    label: str | None
    method: str | None
    counts: dict[str, int] = field(default_factory=dict)  # letter -> votes (letters with no vote left out)
    n_votes: int = 0
    n_unsure: int = 0


def resolve(votes: Iterable[str], k: int, adjudicated: str | None = None) -> Resolution:
    labels = list(votes)
    n_unsure = sum(1 for v in labels if v == UNSURE)
    counts = Counter(v for v in labels if v != UNSURE)
    base = {"counts": dict(sorted(counts.items())), "n_votes": len(labels), "n_unsure": n_unsure}
    if adjudicated is not None:
        return Resolution(ConsensusStatus.resolved.value, adjudicated, ConsensusMethod.adjudicated.value, **base)
    if len(labels) < k:
        return Resolution(ConsensusStatus.open.value, None, None, **base)
    if not counts:
        return Resolution(ConsensusStatus.review.value, None, None, **base)
    ranked = counts.most_common()
    top_label, top = ranked[0]
    if (len(ranked) > 1 and ranked[1][1] == top) or n_unsure >= top:
        return Resolution(ConsensusStatus.review.value, None, None, **base)
    method = ConsensusMethod.unanimous if top == len(labels) else ConsensusMethod.majority
    return Resolution(ConsensusStatus.resolved.value, top_label, method.value, **base)


def soft_labels(counts: dict[str, int], letters: Sequence[str]) -> dict[str, float]:
    """The vote distribution over all of the project's letters (zeros included); empty without votes."""
    total = sum(counts.get(x, 0) for x in letters)
    if total == 0:
        return {}
    return {x: counts.get(x, 0) / total for x in letters}
