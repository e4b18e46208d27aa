"""The inference triple: how much compute one policy call spends.

A triple is (steps, solver, ode|sde) plus the last-step option, written as a string
``steps:solver:mode[:last]``, e.g. ``100:heun:sde:tweedie`` or ``1:euler:ode``.
Classifier artifacts carry a mapping label -> triple string; this module parses it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any

from pydantic import BeforeValidator, WithJsonSchema

from policy.vocab import LAST_STEPS, MAPPING_PRESET_NAMES, SOLVERS, Last, SdeMode, Solver
from policy.vocab import SDE_MODES as MODES

# Network evaluations per integration step. Heun's corrector evaluates at the predicted
# point, so nothing is reused between steps; Euler-Maruyama and SDE-Heun count the same.
_EVALS_PER_STEP = {"euler": 1, "heun": 2, "rk4": 4}


class TripleError(ValueError):
    """A triple string or mapping that cannot be parsed."""


@dataclass(frozen=True, order=True)
class Triple:
    steps: int
    solver: Solver = "euler"
    mode: SdeMode = "ode"
    last: Last = "none"

    def __post_init__(self) -> None:
        if not isinstance(self.steps, int) or isinstance(self.steps, bool) or self.steps < 1:
            raise TripleError(f"steps must be an integer >= 1, got {self.steps!r}")
        if self.solver not in SOLVERS:
            raise TripleError(f"unknown solver {self.solver!r} (choose from {', '.join(SOLVERS)})")
        if self.mode not in MODES:
            raise TripleError(f"unknown mode {self.mode!r} (choose from {', '.join(MODES)})")
        if self.last not in LAST_STEPS:
            raise TripleError(f"unknown last step {self.last!r} (choose from {', '.join(LAST_STEPS)})")

    @classmethod
    def parse(cls, text: str | Triple) -> Triple:
        if isinstance(text, Triple):
            return text
        if not isinstance(text, str):
            raise TripleError(f"a triple is a string like '10:heun:ode', got {text!r}")
        parts = [p.strip().lower() for p in text.strip().split(":")]
        if not 3 <= len(parts) <= 4:
            raise TripleError(f"bad triple {text!r}: expected steps:solver:ode|sde[:none|euler|tweedie]")
        try:
            steps = int(parts[0])
        except ValueError:
            raise TripleError(f"bad triple {text!r}: steps {parts[0]!r} is not an integer") from None
        last = parts[3] if len(parts) == 4 else "none"
        return cls(steps=steps, solver=parts[1], mode=parts[2], last=last)  # type: ignore[arg-type]

    @property
    def nfe(self) -> int:
        """Network evaluations one sample with this triple costs."""
        return self.steps * _EVALS_PER_STEP[self.solver] + (0 if self.last == "none" else 1)

    def __str__(self) -> str:
        return f"{self.steps}:{self.solver}:{self.mode}:{self.last}"


MIN_TRIPLE = Triple(1, "euler", "ode", "none")

# The paper's table "State difficulty categories and their computational requirements".
# The last-step choices (not in that table) follow the paper's Push-T ablation: Tweedie after Heun SDE.
PAPER_MAPPING: dict[str, str] = {
    "I": "1:euler:ode:none",
    "N": "5:euler:ode:none",
    "G": "10:euler:ode:none",
    "S": "50:euler:sde:euler",
    "C": "100:heun:sde:tweedie",
    "E": "1:euler:ode:none",
}

# The paper's three-level variant (Section 3.3): Easy 5 Euler ODE, Medium 10 Heun ODE, Hard 20 RK4 SDE.
# The six labels fold onto the three levels. (An RK4 SDE step advances the drift with RK4 and adds the
# Brownian increment once per step.)
PAPER_THREE_LEVEL_MAPPING: dict[str, str] = {
    "I": "5:euler:ode:none",
    "E": "5:euler:ode:none",
    "N": "10:heun:ode:none",
    "G": "10:heun:ode:none",
    "S": "20:rk4:sde:tweedie",
    "C": "20:rk4:sde:tweedie",
}

MAPPING_PRESETS: dict[str, dict[str, str]] = {
    "paper": PAPER_MAPPING,
    "paper-3level": PAPER_THREE_LEVEL_MAPPING,
}
assert tuple(MAPPING_PRESETS) == MAPPING_PRESET_NAMES, "policy.vocab.MappingPreset names the presets"


def parse_mapping(mapping: Mapping[str, str]) -> dict[str, Triple]:
    """Parse a label -> triple-string mapping (plain data from an artifact manifest)."""
    if not isinstance(mapping, Mapping) or not mapping:
        raise TripleError("a mapping is a non-empty object of label -> 'steps:solver:mode[:last]'")
    out: dict[str, Triple] = {}
    for label, text in mapping.items():
        try:
            out[str(label)] = Triple.parse(text)
        except TripleError as exc:
            raise TripleError(f"mapping entry {label!r}: {exc}") from None
    return out


def format_mapping(mapping: Mapping[str, Triple | str]) -> dict[str, str]:
    return {label: str(Triple.parse(t)) for label, t in mapping.items()}


def most_expensive(mapping: Mapping[str, Triple]) -> Triple:
    """The triple of a mapping with the highest NFE (ties: the later in sort order)."""
    return max(mapping.values(), key=lambda t: (t.nfe, t))


# ------------------------------------------------------------------------------------------- pydantic field types


def _triple_text(value: Any) -> str:
    return str(Triple.parse(value))  # TripleError is a ValueError: pydantic reports it at the field


def _mapping_text(value: Any) -> dict[str, str]:
    if isinstance(value, str):
        if value not in MAPPING_PRESETS:
            raise ValueError(f"unknown preset {value!r} (choose from {', '.join(MAPPING_PRESETS)})")
        value = MAPPING_PRESETS[value]
    if not isinstance(value, Mapping):
        raise ValueError(f"a preset name ({', '.join(MAPPING_PRESETS)}) or an object of label -> triple, "
                         f"got {value!r}")
    return format_mapping(parse_mapping(value))


# A triple setting: any form Triple.parse reads, stored as "steps:solver:mode:last".
TripleText = Annotated[str, BeforeValidator(_triple_text), WithJsonSchema({"type": "string", "format": "triple"})]
# A mapping setting: a preset's name or label -> triple, stored as the full object of normalised triples.
TripleMapping = Annotated[
    dict[str, str], BeforeValidator(_mapping_text),
    WithJsonSchema({"anyOf": [{"enum": list(MAPPING_PRESETS)},
                              {"type": "object", "additionalProperties": {"type": "string", "format": "triple"}}]}),
]


def _mapping_choice(value: Any) -> str | dict[str, str]:
    if isinstance(value, str):
        _mapping_text(value)  # a known preset
        return value
    return _mapping_text(value)


# The same, but a preset keeps its name (a classifier's training resolves it against its snapshot's labels).
MappingChoice = Annotated[
    str | dict[str, str], BeforeValidator(_mapping_choice),
    WithJsonSchema({"anyOf": [{"enum": list(MAPPING_PRESETS)},
                              {"type": "object", "additionalProperties": {"type": "string", "format": "triple"}}]}),
]
