"""Online label smoothing: the phase grammar I -> N -> G/S/C -> E and hysteresis.

A classifier looks at one frame per control step, so one odd frame would flip the budget for a whole action
chunk. Two remedies, usable together:

- grammar: the label may move by at most one level of the phase grammar per control step (I = 0, N = 1,
  G/S/C = 2, E = 3; moves within G/S/C are one step). A label that would skip a level (I straight to C) is
  replaced by the next label on the way (N); it never skips a step, and going back (contact lost: C -> N) is
  allowed one level at a time too. Letters outside the grammar pass through unchanged.
- hysteresis: a new label takes over only after it was proposed `hold` control steps in a row (`hold_up`
  for a label whose triple costs more than the current one, if given, so escalation can be made faster).

The first label of an episode is taken as it is: the grammar constrains transitions, not where a task starts
(a Push-T block can start right beside the disk).
"""

from __future__ import annotations

from collections.abc import Mapping

from policy.runtime.errors import RuntimeConfigError
from policy.vocab import SMOOTHING

GRAMMAR_LEVEL: dict[str, int] = {"I": 0, "N": 1, "G": 2, "S": 2, "C": 2, "E": 3}


def grammar_allows(current: str, new: str) -> bool:
    """True when one control step may go from `current` to `new` (letters outside the grammar: always)."""
    if current not in GRAMMAR_LEVEL or new not in GRAMMAR_LEVEL:
        return True
    return abs(GRAMMAR_LEVEL[current] - GRAMMAR_LEVEL[new]) <= 1


class LabelSmoother:
    """Per-episode state: call `reset()` at every episode start, then `smoother(raw_label) -> label`."""

    def __init__(self, kind: str = "none", hold: int = 2, cost: Mapping[str, int] | None = None,
                 hold_up: int | None = None) -> None:
        if kind not in SMOOTHING:
            raise RuntimeConfigError(f"smoothing: {kind!r} is not one of {', '.join(SMOOTHING)}")
        for name, value in (("hold", hold), ("hold_up", hold_up)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise RuntimeConfigError(f"smoothing {name}: must be an integer >= 1, got {value!r}")
        self.kind = kind
        self.grammar = "grammar" in kind
        self.hysteresis = "hysteresis" in kind
        self.hold = hold
        self.hold_up = hold if hold_up is None else hold_up
        self.cost = dict(cost or {})
        self.reset()

    def reset(self) -> None:
        self.current: str | None = None
        self._pending: str | None = None
        self._count = 0
        self._last_interaction: str | None = None  # the last G/S/C label of this episode

    def _level_label(self, level: int) -> str:
        if level == 0:
            return "I"
        if level == 1:
            return "N"
        if level == 3:
            return "E"
        if self._last_interaction is not None:
            return self._last_interaction
        # never in contact yet: the costliest interaction label is the safe guess
        options = [c for c in "GSC" if c in self.cost] or ["G", "S", "C"]
        return max(options, key=lambda c: (self.cost.get(c, 0), "GSC".index(c)))

    def _toward(self, target: str) -> str:
        cur = self.current
        assert cur is not None
        if not self.grammar or grammar_allows(cur, target):
            return target
        a, b = GRAMMAR_LEVEL[cur], GRAMMAR_LEVEL[target]
        return self._level_label(a + (1 if b > a else -1))

    def __call__(self, label: str) -> str:
        if self.current is None or self.kind == "none":
            self.current = label
        else:
            proposal = self._toward(label)
            if proposal == self.current:
                self._pending, self._count = None, 0
            elif not self.hysteresis:
                self.current = proposal
            else:
                self._count = self._count + 1 if proposal == self._pending else 1
                self._pending = proposal
                up = self.cost.get(proposal, 0) > self.cost.get(self.current, 0)
                if self._count >= (self.hold_up if up else self.hold):
                    self.current, self._pending, self._count = proposal, None, 0
        if GRAMMAR_LEVEL.get(self.current) == 2:
            self._last_interaction = self.current
        return self.current
