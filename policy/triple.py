"""The inference triple: how much compute one policy call spends, and how many actions the call executes.

A triple is (steps, solver, ode|sde) plus the last-step option, written as a string
``steps:solver:mode[:last]``, e.g. ``100:heun:sde:tweedie`` or ``1:euler:ode``. An optional fourth element,
the execution horizon, says how many actions of the predicted chunk run before the next policy call:
``1:euler:ode:euler@15`` (or the object ``{"triple": "1:euler:ode:euler", "action_steps": 15}``). Without it
the call executes the policy's default (the run's `action_steps`, else the checkpoint's `n_action_steps`).
Compute per episode is calls x NFE per call, so a longer horizon spends less per episode at the same NFE.
Classifier artifacts carry a mapping label -> triple string (the horizon inside the string, so a manifest
stays plain strings); this module parses it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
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
    action_steps: int = 0  # actions executed per call; 0: the policy's default

    def __post_init__(self) -> None:
        if not isinstance(self.steps, int) or isinstance(self.steps, bool) or self.steps < 1:
            raise TripleError(f"steps must be an integer >= 1, got {self.steps!r}")
        if self.solver not in SOLVERS:
            raise TripleError(f"unknown solver {self.solver!r} (choose from {', '.join(SOLVERS)})")
        if self.mode not in MODES:
            raise TripleError(f"unknown mode {self.mode!r} (choose from {', '.join(MODES)})")
        if self.last not in LAST_STEPS:
            raise TripleError(f"unknown last step {self.last!r} (choose from {', '.join(LAST_STEPS)})")
        n = self.action_steps
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise TripleError(f"action_steps (actions per call) must be an integer >= 1, got {n!r}")

    @classmethod
    def parse(cls, text: str | Triple | Mapping[str, Any]) -> Triple:
        """'steps:solver:mode[:last][@actions]', a Triple, or {"triple": ..., "action_steps": N}."""
        if isinstance(text, Triple):
            return text
        if isinstance(text, Mapping):
            return cls._parse_object(text)
        if not isinstance(text, str):
            raise TripleError(f"a triple is a string like '10:heun:ode' (or '10:heun:ode@4'), got {text!r}")
        body, at, actions = text.strip().partition("@")
        parts = [p.strip().lower() for p in body.split(":")]
        if not 3 <= len(parts) <= 4:
            raise TripleError(f"bad triple {text!r}: expected steps:solver:ode|sde[:none|euler|tweedie][@actions]")
        try:
            steps = int(parts[0])
        except ValueError:
            raise TripleError(f"bad triple {text!r}: steps {parts[0]!r} is not an integer") from None
        n = 0
        if at:
            if not actions.strip().isdigit() or int(actions) < 1:
                raise TripleError(f"bad triple {text!r}: actions per call {actions.strip()!r} after '@' must be "
                                  "an integer >= 1")
            n = int(actions)
        last = parts[3] if len(parts) == 4 else "none"
        return cls(steps=steps, solver=parts[1], mode=parts[2], last=last, action_steps=n)  # type: ignore[arg-type]

    @classmethod
    def _parse_object(cls, obj: Mapping[str, Any]) -> Triple:
        unknown = sorted(set(obj) - {"triple", "action_steps"})
        if unknown or "triple" not in obj:
            hint = (" ('horizon' is the checkpoint's chunk length; the actions executed per call are "
                    "'action_steps')" if "horizon" in unknown else "")
            raise TripleError(f"a triple object has 'triple' and optionally 'action_steps', got keys "
                              f"{sorted(obj)}{hint}")
        base = obj["triple"]
        if not isinstance(base, str) or "@" in base:
            raise TripleError(f"'triple' must be a string like '10:heun:ode' (the horizon goes in 'action_steps'), "
                              f"got {base!r}")
        triple = cls.parse(base)
        n = obj.get("action_steps")
        if n is None:
            return triple
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise TripleError(f"'action_steps' (actions per call) must be an integer >= 1, got {n!r}")
        return triple.with_action_steps(n)

    def with_action_steps(self, n: int | None) -> Triple:
        """The same triple executing `n` actions per call (None or 0: the policy's default)."""
        return replace(self, action_steps=int(n or 0))

    @property
    def sampler(self) -> Triple:
        """What the sampler integrates (the horizon stripped): calls that differ only in horizon share it."""
        return self.with_action_steps(0) if self.action_steps else self

    def actions_for(self, default: int) -> int:
        """Actions this call executes when the policy's default is `default`."""
        return self.action_steps or int(default)

    @property
    def nfe(self) -> int:
        """Network evaluations one sample with this triple costs."""
        return self.steps * _EVALS_PER_STEP[self.solver] + (0 if self.last == "none" else 1)

    def __str__(self) -> str:
        text = f"{self.steps}:{self.solver}:{self.mode}:{self.last}"
        return f"{text}@{self.action_steps}" if self.action_steps else text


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


def parse_mapping(mapping: Mapping[str, Any]) -> dict[str, Triple]:
    """Parse a label -> triple mapping (plain data from an artifact manifest): each value a string
    'steps:solver:mode[:last][@actions]' or an object {"triple": ..., "action_steps": N}."""
    if not isinstance(mapping, Mapping) or not mapping:
        raise TripleError("a mapping is a non-empty object of label -> 'steps:solver:mode[:last][@actions]'")
    out: dict[str, Triple] = {}
    for label, text in mapping.items():
        try:
            out[str(label)] = Triple.parse(text)
        except TripleError as exc:
            raise TripleError(f"mapping entry {label!r}: {exc}") from None
    return out


def format_mapping(mapping: Mapping[str, Any]) -> dict[str, str]:
    """label -> the triple's string (a horizon as '@N'): the form manifests and results store."""
    return {label: str(Triple.parse(t)) for label, t in mapping.items()}


def most_expensive(mapping: Mapping[str, Triple]) -> Triple:
    """The triple of a mapping with the highest NFE per call (ties: the later in sort order), at the policy's
    default horizon: max compute is the costliest call made as often as the policy was trained to."""
    return max(mapping.values(), key=lambda t: (t.nfe, t)).sampler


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


# A triple setting: any form Triple.parse reads, stored as "steps:solver:mode:last[@actions]".
TripleText = Annotated[str, BeforeValidator(_triple_text), WithJsonSchema({"type": "string", "format": "triple"})]
# a mapping's value: the string, or the object form with the horizon apart
_VALUE_SCHEMA = {"anyOf": [{"type": "string", "format": "triple"},
                           {"type": "object", "required": ["triple"],
                            "properties": {"triple": {"type": "string", "format": "triple"},
                                           "action_steps": {"type": "integer", "minimum": 1}},
                            "additionalProperties": False}]}
# A mapping setting: a preset's name or label -> triple, stored as the full object of normalised triples.
TripleMapping = Annotated[
    dict[str, str], BeforeValidator(_mapping_text),
    WithJsonSchema({"anyOf": [{"enum": list(MAPPING_PRESETS)},
                              {"type": "object", "additionalProperties": _VALUE_SCHEMA}]}),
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
                              {"type": "object", "additionalProperties": _VALUE_SCHEMA}]}),
]
