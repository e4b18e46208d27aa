"""Rollout modes and the triples they use.

    max                every step the most expensive triple of the mapping (or the run's max_triple)
    min                every step 1 Euler ODE step (1:euler:ode:none)
    fixed:T            every step triple T (e.g. fixed:10:heun:ode; fixed:10:heun:ode@4 executes 4 actions a call)
    adaptive           one mode per classifier: its labels pick the triple (adaptive:NAME)
    oracle             the privileged phase from the simulator picks the triple
    random             one per reference: labels drawn from the reference run's label histogram (random:NAME)
    matched            one per reference: the single grid triple whose NFE is closest to the reference run's
                       mean NFE per call, executing the reference's mean actions per call (matched:NAME)
    frontier           the fixed-budget frontier: one fixed:T mode per triple of FRONTIER_GRID (and max), so the
                       summary can name the cheapest uniform budget that does as well as max; with the run's
                       frontier_action_steps, each grid triple also at those actions per call (fixed:T@N)

The reference of random/matched is each adaptive classifier, or the oracle run when no classifier is given.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

from policy.runtime.errors import RuntimeConfigError
from policy.triple import MIN_TRIPLE, Triple, TripleError
from policy.vocab import LAST_STEPS, ROLLOUT_MODES

KINDS: tuple[str, ...] = ROLLOUT_MODES

# The SIP ablation grid (bench/sip_ablation.py): steps x {Euler, Heun} x {ODE, SDE} x last step.
GRID_STEPS: tuple[int, ...] = (1, 5, 10, 25, 50, 100)
GRID_METHODS: tuple[tuple[str, str], ...] = (("euler", "ode"), ("heun", "ode"), ("euler", "sde"), ("heun", "sde"))
GRID_LASTS: tuple[str, ...] = LAST_STEPS
ABLATION_GRID: tuple[Triple, ...] = tuple(
    Triple(s, solver, mode, last)  # type: ignore[arg-type]
    for s in GRID_STEPS for solver, mode in GRID_METHODS for last in GRID_LASTS
)

# The uniform budgets a user would try before an adaptive one: few Euler/Heun ODE steps (with the Euler last
# step that removes the residual noise of a learned velocity at t = 0) and few-step SDEs.
FRONTIER_GRID: tuple[Triple, ...] = tuple(Triple.parse(t) for t in (
    "1:euler:ode:euler", "2:euler:ode:euler", "3:euler:ode:euler", "5:euler:ode:euler", "10:euler:ode:euler",
    "25:euler:ode:euler", "2:heun:ode:euler", "5:heun:ode:euler", "10:heun:ode:euler",
    "5:euler:sde:tweedie", "10:euler:sde:tweedie", "25:euler:sde:tweedie"))


@dataclass(frozen=True)
class ModeSpec:
    name: str  # unique key in the results (e.g. "adaptive:cnn")
    kind: str  # one of KINDS
    triple: Triple | None = None  # max / min / fixed (matched: set once its reference ran)
    classifier: str | None = None  # adaptive: the classifier's name
    reference: str | None = None  # random / matched: the mode whose labels or NFE they follow

    @property
    def title(self) -> str:
        if self.kind == "adaptive":
            return f"Adaptive ({self.classifier})"
        if self.kind in ("random", "matched"):
            ref = (self.reference or "").partition(":")[2] or self.reference
            return f"{self.kind.capitalize()} ({ref})"
        if self.kind == "fixed":
            return f"Fixed {self.triple}"
        return {"max": "Max compute", "min": "Min compute", "oracle": "Oracle labels"}[self.kind]


def mode_items(modes: str | Sequence[str]) -> list[str]:
    """The modes of 'max,min,fixed:10:heun:ode' (or a list), each checked on its own: a known kind, a fixed
    triple that parses, no argument elsewhere. A bad one raises ValueError (the caller names the field)."""
    if not isinstance(modes, str | list | tuple) or not all(isinstance(m, str) for m in modes):
        raise ValueError(f"expected comma-separated modes, got {modes!r}")
    items = [m.strip() for m in (modes.split(",") if isinstance(modes, str) else modes) if m and m.strip()]
    if not items:
        raise ValueError("give at least one of " + ", ".join(KINDS))
    for item in items:
        kind, _, rest = item.partition(":")
        if kind.lower() not in KINDS:
            raise ValueError(f"unknown mode {item!r} (choose from {', '.join(KINDS)}, fixed:TRIPLE)")
        if kind.lower() == "fixed":
            try:
                Triple.parse(rest)
            except TripleError as exc:
                raise ValueError(f"{item!r}: {exc}") from None
        elif kind.lower() == "frontier" and rest:
            raise ValueError(f"{item!r}: frontier takes no argument (its grid is FRONTIER_GRID)")
        elif rest:
            raise ValueError(f"{item!r}: only fixed takes an argument")
    return items


def parse_modes(modes: str | Sequence[str], classifiers: Sequence[str],
                frontier_action_steps: Sequence[int] = ()) -> list[ModeSpec]:
    """'max,min,adaptive,oracle,random,matched,fixed:10:heun:ode' -> ModeSpecs in run order.

    Adaptive modes run first (random and matched need their label histograms and NFE), then the oracle, the
    fixed budgets, and last random/matched. `frontier_action_steps`: the frontier's grid also runs at each
    of these actions per call (fixed:T@N), so the cheapest fixed setting is a triple and a horizon.
    """
    try:
        items = mode_items(modes)
    except ValueError as exc:
        raise RuntimeConfigError(f"modes: {exc}") from None
    seen: dict[str, ModeSpec] = {}
    wants = {k: False for k in ("adaptive", "oracle", "random", "matched")}
    fixed: list[ModeSpec] = []
    simple: list[ModeSpec] = []
    frontier = False
    for item in items:
        kind, _, rest = item.partition(":")
        kind = kind.lower()
        if kind == "fixed":
            t = Triple.parse(rest)
            fixed.append(ModeSpec(f"fixed:{t}", "fixed", t))
        elif kind == "frontier":
            frontier = True
        elif kind in wants:
            wants[kind] = True
        else:
            simple.append(ModeSpec(kind, kind, MIN_TRIPLE if kind == "min" else None))
    if frontier:
        # the frontier is defined against max, so it runs in the same run on the same episodes
        if not any(m.kind == "max" for m in simple):
            simple.insert(0, ModeSpec("max", "max"))
        given = {m.triple for m in fixed}
        grid = [*FRONTIER_GRID, *(t.with_action_steps(n) for n in frontier_action_steps for t in FRONTIER_GRID)]
        fixed += [ModeSpec(f"fixed:{t}", "fixed", t) for t in grid if t not in given]
    if wants["adaptive"] and not classifiers:
        raise RuntimeConfigError("modes: adaptive needs at least one classifier")
    refs: list[str] = []
    out: list[ModeSpec] = []
    if wants["adaptive"] or ((wants["random"] or wants["matched"]) and classifiers):
        for c in classifiers:
            out.append(ModeSpec(f"adaptive:{c}", "adaptive", classifier=c))
            refs.append(f"adaptive:{c}")
    if wants["oracle"] or ((wants["random"] or wants["matched"]) and not classifiers):
        out.append(ModeSpec("oracle", "oracle"))
        if not classifiers:
            refs.append("oracle")
    out += simple + fixed
    for kind in ("random", "matched"):
        if wants[kind]:
            for r in refs:
                ref_name = r.partition(":")[2] or r
                out.append(ModeSpec(f"{kind}:{ref_name}", kind, reference=r))
    for m in out:
        if m.name in seen:
            raise RuntimeConfigError(f"modes: {m.name!r} given twice")
        seen[m.name] = m
    return out


def matched_triple(mean_nfe: float, candidates: Iterable[Triple] = ABLATION_GRID) -> Triple:
    """The candidate whose NFE is closest to `mean_nfe` (ties: the cheaper, then ODE, then no last step)."""
    pool = sorted(set(candidates))
    if not pool:
        raise RuntimeConfigError("matched mode: no candidate triples")
    return min(pool, key=lambda t: (abs(t.nfe - mean_nfe), t.nfe, t.mode == "sde", LAST_STEPS.index(t.last), str(t)))


def matched_horizon(calls: int, actions: int | None, default: int) -> int:
    """The actions per call of a matched mode: its reference's mean over calls (`actions`: the horizons its calls
    executed, summed), to the nearest integer, so both run about as many calls per episode; 0 (the policy's
    default) when that is the default or the reference's horizons are not known."""
    if not calls or actions is None:
        return 0
    n = max(1, round(actions / calls))
    return 0 if n == int(default) else n


def label_histogram(labels: Iterable[str | None]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for label in labels:
        if label is not None:
            counts[label] = counts.get(label, 0) + 1
    return dict(sorted(counts.items()))


def max_triple_of(mapping: Mapping[str, Triple]) -> Triple:
    """The mapping's costliest call, at the policy's default horizon (max compute is not a longer horizon)."""
    return max(mapping.values(), key=lambda t: (t.nfe, t)).sampler
