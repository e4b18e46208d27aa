"""How a frame's votes resolve: a pure function, so the stored consensus can always be checked against it.

- fewer than k votes: "open" (no label yet);
- an adjudicated label (a researcher's decision) wins whatever the votes say: "resolved", method "adjudicated";
- a tie for the most votes, or at least as many "unsure" votes as the leading label has: "review";
- votes a reviewer rejected: "review" until a researcher adjudicates the frame or the rejection is withdrawn;
- else the project's rule decides whether the leading label resolves the frame:
  - "majority" (strict): it has more than half of the frame's votes ("unsure" votes count in the total), else
    "review" (no majority: with k = 5, N N G S C is 2 of 5);
  - "plurality": it has the most votes and at least `min_share` of them (0: any plurality), else "review".
- the method says what the winning label had: "unanimous" (every vote), "majority" (more than half), or
  "plurality" (the most, but not more than half).
Soft labels are the vote distribution over the project's letters ("unsure" left out).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum

from app.models import UNSURE, ConsensusMethod, ConsensusStatus


class Rule(StrEnum):
    majority = "majority"
    plurality = "plurality"


RULE_NAMES = {
    Rule.majority: "strict majority: more than half of a frame's votes",
    Rule.plurality: "plurality: the most votes",
}

# Why a frame with all its votes is in review.
TIE, UNSURE_REASON, NO_MAJORITY, BELOW_SHARE = "tie", "unsure", "no majority", "below minimum share"
REJECTED = "rejected"  # a reviewer rejected the votes


@dataclass(frozen=True)
class Resolution:
    status: str
    label: str | None
    method: str | None
    counts: dict[str, int] = field(default_factory=dict)  # letter -> votes (letters with no vote left out)
    n_votes: int = 0
    n_unsure: int = 0
    reason: str | None = None  # why it is in review (TIE, UNSURE_REASON, NO_MAJORITY, BELOW_SHARE)


def describe_rule(rule: str, min_share: float) -> str:
    """The rule as people read it: "strict majority: ..." or "plurality: the most votes, at least 40% of them"."""
    text = RULE_NAMES[Rule(rule)]
    if rule == Rule.plurality and min_share > 0:
        text += f", at least {round(100 * min_share)}% of them"
    return text


def resolve(
    votes: Iterable[str], k: int, adjudicated: str | None = None, rule: str = Rule.plurality.value,
    min_share: float = 0.0, rejected: bool = False,
) -> Resolution:
    """`rejected`: a reviewer rejected the frame's votes, so they resolve nothing until a researcher decides."""
    labels = list(votes)
    n_unsure = sum(1 for v in labels if v == UNSURE)
    counts = Counter(v for v in labels if v != UNSURE)
    base = {"counts": dict(sorted(counts.items())), "n_votes": len(labels), "n_unsure": n_unsure}
    if adjudicated is not None:
        return Resolution(ConsensusStatus.resolved.value, adjudicated, ConsensusMethod.adjudicated.value, **base)
    if len(labels) < k:
        return Resolution(ConsensusStatus.open.value, None, None, **base)
    review = ConsensusStatus.review.value
    if rejected:
        return Resolution(review, None, None, **base, reason=REJECTED)
    if not counts:
        return Resolution(review, None, None, **base, reason=UNSURE_REASON)
    ranked = counts.most_common()
    top_label, top = ranked[0]
    n = len(labels)
    if len(ranked) > 1 and ranked[1][1] == top:
        return Resolution(review, None, None, **base, reason=TIE)
    if n_unsure >= top:
        return Resolution(review, None, None, **base, reason=UNSURE_REASON)
    if rule == Rule.majority and 2 * top <= n:
        return Resolution(review, None, None, **base, reason=NO_MAJORITY)
    if rule == Rule.plurality and top < min_share * n - 1e-9:
        return Resolution(review, None, None, **base, reason=BELOW_SHARE)
    if top == n:
        method = ConsensusMethod.unanimous
    elif 2 * top > n:
        method = ConsensusMethod.majority
    else:
        method = ConsensusMethod.plurality
    return Resolution(ConsensusStatus.resolved.value, top_label, method.value, **base)


def review_reason(counts: dict[str, int], n_unsure: int, k: int, rule: str, min_share: float,
                  rejected: bool = False) -> str | None:
    """Why a stored consensus (counts, unsure votes) is in review, recomputed from what it stores."""
    votes = [label for label, n in counts.items() for _ in range(n)] + [UNSURE] * n_unsure
    return resolve(votes, min(k, len(votes)), rule=rule, min_share=min_share, rejected=rejected).reason


def soft_labels(counts: dict[str, int], letters: Sequence[str]) -> dict[str, float]:
    """The vote distribution over all of the project's letters (zeros included); empty without votes."""
    total = sum(counts.get(x, 0) for x in letters)
    if total == 0:
        return {}
    return {x: counts.get(x, 0) / total for x in letters}
