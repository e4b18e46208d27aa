"""One typed configuration per run of the runtime: `RolloutConfig` (run_rollouts) and `CalibrationConfig`
(calibrate). The CLI (`dasip rollout`, `dasip calibrate`), the rollout and calibrate jobs (whose params are
these models plus the ids they resolve) and the runtime all validate through them, and the new-job form is
drawn from their JSON schema: adding an option is adding one field here (docs/runtime.md).

Settings only: what a run is given to work on (a policy or its checkpoint folder, the classifiers, a video
folder, a test environment factory) are arguments of `run_rollouts` and `calibrate`. `plan_run` checks a
configuration against what those things are (the checkpoint's task and horizon; the classifiers' names,
classes, tasks and mappings) from plain data, so a job's submission checks the same as the runtime without
loading a network. This module imports no torch (the web process validates with it).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, Self

from pydantic import AliasChoices, BeforeValidator, Field, WithJsonSchema, field_validator, model_validator

from policy.configs import Config, FieldError
from policy.configuration_sip import max_action_steps
from policy.runtime.errors import RuntimeConfigError
from policy.runtime.modes import ModeSpec, max_triple_of, mode_items, parse_modes
from policy.triple import PAPER_MAPPING, Triple, TripleError, TripleMapping, TripleText, parse_mapping
from policy.vocab import DEFAULT_MODES, ROLLOUT_MODES, Device, Smoothing, Task

SEED_MAX = 2**31 - 1
NAME_RE = re.compile(r"[\w.\-]+")  # a classifier's name in the results (a mode is named adaptive:NAME)


# ------------------------------------------------------------------------------------------- field types


def _listed(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _seeds(value: Any) -> Any:
    if isinstance(value, int) and not isinstance(value, bool):
        return [value]  # one seed
    return _listed(value)


def escalation(value: Any) -> dict[str, int]:
    """`escalate` from "E:3,S:5" or {"E": 3}: label -> control steps in a row before the escalation triple
    (ValueError without the field's name; `parse_escalate` names it)."""
    if value is None or value == "":
        return {}
    if isinstance(value, str):
        items = []
        for part in value.split(","):
            label, sep, n = part.strip().partition(":")
            if not sep or not n.strip().isdigit():
                raise ValueError(f"{part.strip()!r} is not LABEL:STEPS (e.g. E:3)")
            items.append((label.strip(), int(n)))
    elif isinstance(value, Mapping):
        items = list(value.items())
    else:
        raise ValueError(f"expected LABEL:STEPS[,...] or an object, got {value!r}")
    out: dict[str, int] = {}
    for label, n in items:
        if not isinstance(label, str) or not label:
            raise ValueError(f"bad label {label!r}")
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"{label}: the steps in a row must be an integer >= 1, got {n!r}")
        out[label] = int(n)
    return out


def parse_escalate(value: Any) -> dict[str, int]:
    """`escalation(value)`, a bad one raising RuntimeConfigError("escalate: ...")."""
    try:
        return escalation(value)
    except ValueError as exc:
        raise RuntimeConfigError(f"escalate: {exc}") from None


def check_escalate(escalate: Mapping[str, int], labels: Sequence[str], where: str = "the mapping") -> None:
    """Every escalated label must be one of `labels` (a mapping's, or a classifier's classes)."""
    unknown = sorted(set(escalate) - set(labels))
    if unknown:
        raise RuntimeConfigError(f"escalate: label(s) {', '.join(unknown)} not in {where} ({', '.join(labels)})")


Escalation = Annotated[
    dict[str, int], BeforeValidator(escalation),
    WithJsonSchema({"anyOf": [{"type": "string", "format": "escalation"},
                              {"type": "object", "additionalProperties": {"type": "integer", "minimum": 1}}]}),
]
Seed = Annotated[int, Field(ge=0, le=SEED_MAX)]
ActionSteps = Annotated[int, Field(ge=1, le=64)]


def _horizons(value: Any) -> Any:
    if isinstance(value, str):  # "8,15" from a form or the CLI
        try:
            return [int(v) for v in value.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"expected comma-separated actions per call (e.g. 8,15), got {value!r}") from None
    return _seeds(value)


def _distinct(values: list[int] | None) -> list[int] | None:
    if values is not None and len(set(values)) != len(values):
        raise ValueError(f"repeated values in {values}")
    return values


Horizons = Annotated[list[ActionSteps], BeforeValidator(_horizons)]
Triples = Annotated[list[TripleText], BeforeValidator(_listed)]
Modes = Annotated[str, BeforeValidator(lambda v: ",".join(mode_items(v)))]


# ------------------------------------------------------------------------------------------- the models


class RunSettings(Config):
    """What a rollout and a calibration share: the controller's options and the runtime's resources."""

    error = RuntimeConfigError

    env: Task = Field("pusht", description="the task (it must be the checkpoint's)")
    inference_seeds: Annotated[list[Seed], BeforeValidator(_seeds)] = Field(
        [0], min_length=1, max_length=100,
        validation_alias=AliasChoices("inference_seeds", "sample_seeds"),  # the older name is still read
        description="seeds of the sampler's noise; every episode runs once per inference seed (the spread is "
                    "across them)")
    vector: int = Field(8, ge=1, le=256, description="environments run side by side (grouped policy calls)")
    mapping: TripleMapping | None = Field(
        None, description="label -> triple for this run: a preset (paper, paper-3level) or an object; replaces "
                          "every classifier's own mapping")
    max_triple: TripleText | None = Field(None, description="triple of the max mode (default: the mapping's "
                                                            "costliest)")
    confidence_threshold: float | None = Field(None, ge=0.0, le=1.0,
                                               description="below it the costlier triple of the top two labels "
                                                           "is used")
    smoothing: Smoothing = Field("none", description="label smoothing: the phase grammar and/or hysteresis")
    hold: int = Field(2, ge=1, le=1000, description="hysteresis: control steps a new label must persist")
    hold_up: int | None = Field(None, ge=1, le=1000,
                                description="hysteresis for a costlier label (default: hold)")
    escalate: Escalation | None = Field(
        None, description="adaptive: LABEL:N[,...]; a label kept more than N control steps in a row gets "
                          "escalate_triple until it changes (e.g. E:3)")
    escalate_triple: TripleText | None = Field(None, description="triple of an escalated step (default: the "
                                                                 "max triple)")
    frame_size: int = Field(96, ge=8, le=1024, description="side the classifier's frame is rendered at")
    max_steps: int | None = Field(None, ge=1, le=100000, description="override the task's step limit")
    action_steps: int | None = Field(None, ge=1, le=64,
                                     description="actions executed per policy call (default: the checkpoint's "
                                                 "n_action_steps)")
    threads: int | None = Field(None, ge=1, le=256, description="torch threads (default: torch's)")
    device: Device = Field("cpu", description="cpu, cuda or auto (cuda when there is a GPU)")

    @field_validator("inference_seeds")
    @classmethod
    def _different(cls, seeds: list[int]) -> list[int]:
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"repeated seeds in {seeds}: give different inference seeds")
        return seeds

    @field_validator("escalate")
    @classmethod
    def _off(cls, escalate: dict[str, int] | None) -> dict[str, int] | None:
        return escalate or None  # "" and {} mean off


class RolloutConfig(RunSettings):
    """Every mode of a rollout run on the same env seeds (seed .. seed + episodes - 1) and inference seeds."""

    modes: Modes = Field(DEFAULT_MODES, description="comma-separated: max, min, adaptive, oracle, random, "
                                                    "matched, frontier, fixed:TRIPLE",
                         # the modes a form offers as checkboxes (the default ones ticked); fixed:T is typed
                         json_schema_extra={"choices": [m for m in ROLLOUT_MODES if m != "fixed"]})
    episodes: int = Field(50, ge=1, le=10000, description="episodes per mode and inference seed")
    seed: Seed = Field(100000, description="env seed of the first episode (Push-T test states from 100000)")
    batched: bool = Field(True, description="group environments by triple (one sampler call per group)")
    matched_candidates: Triples | None = Field(
        None, min_length=1, description="triples the matched mode picks from (default: the ablation grid and "
                                        "the mapping's triples)")
    video_size: int = Field(256, ge=16, le=1024, description="side of the episode videos")
    video_episodes: int | None = Field(None, ge=0, le=10000,
                                       description="videos per mode (first inference seed); empty: all")
    record_phase: bool = Field(True, description="log the oracle phase at every control step (all modes)")
    frontier_action_steps: Horizons | None = Field(
        None, min_length=1, max_length=8,
        description="the frontier mode also runs every grid triple at each of these actions per call (e.g. 15: "
                    "fixed:T@15 beside fixed:T at the policy's default)")

    @field_validator("frontier_action_steps")
    @classmethod
    def _frontier_distinct(cls, values: list[int] | None) -> list[int] | None:
        return _distinct(values)


class CalibrationConfig(RunSettings):
    """Per label, the cheapest triple within `tolerance` of all-max success on the validation seeds."""

    seed: Seed = Field(300000, description="first validation seed (seed .. seed + episodes - 1)")
    episodes: int = Field(50, ge=1, le=10000, description="validation episodes")
    test_seed: Seed = Field(100000, description="first test seed (the validation seeds must avoid the test seeds)")
    test_episodes: int = Field(50, ge=0, le=10000, description="test episodes to avoid")
    grid: Triples | None = Field(None, description="candidate triples (default: the 72-triple ablation grid)")
    tolerance: float = Field(0.02, ge=0.0, lt=1.0, description="allowed success loss against all-max "
                                                               "(0.02 = 2 points)")
    min_share: float = Field(0.0, ge=0.0, lt=1.0,
                             description="labels below this share of the all-max calls skip their search "
                                         "(cheapest candidate; the whole-mapping check decides)")
    margin_se: float = Field(0.0, ge=0.0, le=5.0,
                             description="the floor rises by this many standard errors of a success-rate "
                                         "difference (1: within the tolerance with some confidence, not by luck "
                                         "of the seeds)")
    backoff_slack: int = Field(1, ge=0, le=1000,
                               description="episodes a costlier back-off step must win back beyond the cheaper "
                                           "steps' best (a one-episode lead on the same seeds is noise)")
    verify: bool = Field(True, description="finally run the whole new mapping once (and back off if it fails)")
    flat: bool = Field(True, description="also try one triple for every label (needs verify): when that is as "
                                         "cheap, the mapping returned is flat and the classifier adds nothing")
    horizons: Horizons | None = Field(
        None, min_length=1, max_length=4,
        description="actions per call a label may get besides the policy's default (e.g. 15): after the triples, "
                    "each label tries each horizon in a whole-mapping run; kept when it passes the floor at less "
                    "NFE per episode (needs verify)")
    search_triples: bool = Field(True, description="search each label's triple; off: keep the base mapping's "
                                                   "triples (a horizon-only calibration)")

    @field_validator("horizons")
    @classmethod
    def _horizons_distinct(cls, values: list[int] | None) -> list[int] | None:
        return _distinct(values)

    @field_validator("grid")
    @classmethod
    def _some(cls, grid: list[str] | None) -> list[str] | None:
        if grid is not None and not grid:
            raise ValueError("give at least one candidate triple (or none: the ablation grid)")
        return grid

    @model_validator(mode="after")
    def _seeds_apart(self) -> Self:
        val = range(self.seed, self.seed + self.episodes)
        test = range(self.test_seed, self.test_seed + self.test_episodes)
        if len(test) and val.start < test.stop and test.start < val.stop:
            raise FieldError("seed", f"validation seeds {val.start}..{val.stop - 1} overlap the test seeds "
                                     f"{test.start}..{test.stop - 1}; calibrate on other seeds")
        if self.horizons and not self.verify:
            raise FieldError("horizons", "a label's horizon is tried in whole-mapping runs, which need verify")
        if self.min_share > 0 and not self.verify:
            raise FieldError("min_share", "skipping a rare label's search needs the whole-mapping check (verify), "
                                          "which is what decides its triple")
        return self

    def rollout(self, modes: str = "max") -> RolloutConfig:
        """The rollout settings its runs use (validation seeds, no videos)."""
        shared = self.model_dump(include=set(RunSettings.model_fields))
        return RolloutConfig(**shared, modes=modes, episodes=self.episodes, seed=self.seed)


# ------------------------------------------------------------------------------------------- checks with things


@dataclass(frozen=True)
class CheckpointInfo:
    """What a configuration is checked against in a policy checkpoint (its config.json)."""

    task: str = "unknown"
    horizon: int | None = None
    n_obs_steps: int | None = None

    @classmethod
    def of(cls, config: Any) -> CheckpointInfo:
        """From a SIPConfig or a checkpoint's config.json dict."""
        get = config.get if isinstance(config, Mapping) else lambda k, d=None: getattr(config, k, d)
        return cls(str(get("task", "unknown") or "unknown"), get("horizon"), get("n_obs_steps"))


@dataclass(frozen=True)
class ClassifierInfo:
    """A classifier of a run as plain data: its name in the results, classes, task and own mapping."""

    name: str
    classes: tuple[str, ...]
    mapping: Mapping[str, str]
    env: str = ""  # the task whose frames it learned from ("": not recorded)
    source: str = ""  # artifact id or folder, for messages


@dataclass
class RunPlan:
    """A configuration checked against its checkpoint and classifiers: the mappings, triples and modes."""

    modes: list[ModeSpec]
    run_mapping: dict[str, Triple]
    max_triple: Triple
    clf_mappings: dict[str, dict[str, Triple]]
    escalate: dict[str, int] = field(default_factory=dict)
    escalate_triple: Triple | None = None

    def escalation(self) -> dict[str, Any]:
        """The escalation as results and evidence store it (both None when off)."""
        on = bool(self.escalate)
        return {"escalate": dict(self.escalate) if on else None,
                "escalate_triple": str(self.escalate_triple) if on else None}


def plan_run(cfg: RunSettings, classifiers: Sequence[ClassifierInfo], checkpoint: CheckpointInfo | None = None,
             *, modes: str | None = None, classifier_field: str = "classifiers",
             check_tasks: bool = True) -> RunPlan:
    """Check `cfg` against the checkpoint and the classifiers (RuntimeConfigError naming the field) and plan
    the run. `modes`: the rollout's (default: cfg.modes, or max for a calibration); `classifier_field`: the
    field a classifier error names (calibrations have one `classifier`); `check_tasks`: False for test envs."""

    def where(i: int) -> str:
        return classifier_field if classifier_field != "classifiers" else f"classifiers[{i}]"

    if checkpoint is not None:
        check_checkpoint(cfg, checkpoint, check_tasks=check_tasks)
    names = [c.name for c in classifiers]
    if len(set(names)) != len(names):
        raise RuntimeConfigError(f"{classifier_field}: names must differ, got {names}")
    for i, c in enumerate(classifiers):
        if not c.name or not NAME_RE.fullmatch(c.name):
            raise RuntimeConfigError(f"{where(i)}: name {c.name!r} must be letters, digits, '.', '-' or '_'")
        if check_tasks and c.env and c.env != cfg.env:
            what = f"artifact {c.source}" if c.source else f"classifier {c.name!r}"
            raise RuntimeConfigError(f"{where(i)}: {what} learned from {c.env!r} frames, this run is on "
                                     f"{cfg.env!r} (choose a classifier trained on {cfg.env} frames, or the "
                                     "matching task)")
    override = parse_mapping(cfg.mapping) if cfg.mapping is not None else None
    clf_mappings: dict[str, dict[str, Triple]] = {}
    for i, c in enumerate(classifiers):
        if override is not None:
            missing = [k for k in c.classes if k not in override]
            if missing:
                raise RuntimeConfigError(f"mapping: no triple for classifier {c.name!r}'s classes {missing}")
            clf_mappings[c.name] = override
            continue
        try:
            own = parse_mapping(c.mapping)
        except TripleError as exc:
            raise RuntimeConfigError(f"{where(i)}: classifier {c.name!r}: mapping: {exc}") from None
        missing = [k for k in c.classes if k not in own]
        if missing:
            raise RuntimeConfigError(f"{where(i)}: classifier {c.name!r}: mapping has no triple for classes "
                                     f"{missing}")
        clf_mappings[c.name] = own
    if override is not None:
        run_mapping = override
    elif classifiers:
        run_mapping = clf_mappings[classifiers[0].name]
    else:
        run_mapping = parse_mapping(PAPER_MAPPING)
    max_t = Triple.parse(cfg.max_triple) if cfg.max_triple is not None else max_triple_of(run_mapping)
    escalate = dict(cfg.escalate or {})
    for name, mapping in clf_mappings.items():
        check_escalate(escalate, list(mapping), f"the mapping of classifier {name!r}")
    esc_t = Triple.parse(cfg.escalate_triple) if cfg.escalate_triple is not None else max_t
    run_modes = modes if modes is not None else getattr(cfg, "modes", "max")
    planned = parse_modes(run_modes, names, getattr(cfg, "frontier_action_steps", None) or ())
    plan = RunPlan(planned, run_mapping, max_t, clf_mappings, escalate, esc_t)
    if checkpoint is not None:
        check_horizons(plan, checkpoint, getattr(cfg, "horizons", None), override=override is not None,
                       classifier_field=classifier_field)
    return plan


def check_horizons(plan: RunPlan, checkpoint: CheckpointInfo, extra: Sequence[int] | None = None, *,
                   override: bool = False, classifier_field: str = "classifiers") -> None:
    """Every triple's actions per call (and every `extra` horizon) fit the checkpoint's chunk; an error starts
    with the field it came from ('mapping: entry 'C': 2:euler:ode:none@20 executes 20 actions per call; ...').
    `override`: the run mapping is the run's own `mapping` setting (else the classifiers' manifests')."""
    if not checkpoint.horizon or not checkpoint.n_obs_steps:
        return
    most = max_action_steps(int(checkpoint.horizon), int(checkpoint.n_obs_steps))
    why = (f"this checkpoint executes at most {most} (horizon {checkpoint.horizon}, {checkpoint.n_obs_steps} "
           "observed steps)")
    named: list[tuple[str, Triple | None]] = [("max_triple", plan.max_triple), ("escalate_triple", plan.escalate_triple)]
    if override:
        named += [(f"mapping: entry {k!r}", t) for k, t in plan.run_mapping.items()]
    else:
        for i, (name, mapping) in enumerate(plan.clf_mappings.items()):
            where = classifier_field if classifier_field != "classifiers" else f"classifiers[{i}]"
            named += [(f"{where}: classifier {name!r}: mapping entry {k!r}", t) for k, t in mapping.items()]
        named += [(f"mapping: entry {k!r}", t) for k, t in plan.run_mapping.items()]  # oracle runs: the base
    named += [("modes", m.triple) for m in plan.modes]
    for where, t in named:
        if t is not None and t.action_steps > most:
            raise RuntimeConfigError(f"{where}: {t} executes {t.action_steps} actions per call; {why}")
    for n in extra or ():
        if n > most:
            raise RuntimeConfigError(f"horizons: {n} actions per call; {why}")


def check_checkpoint(cfg: RunSettings, checkpoint: CheckpointInfo, *, check_tasks: bool = True) -> None:
    """The checkpoint's task is the run's, and it can execute `action_steps` actions per call."""
    if check_tasks and checkpoint.task not in ("unknown", cfg.env):
        raise RuntimeConfigError(f"env: the checkpoint was trained on {checkpoint.task!r}, not {cfg.env!r}")
    if cfg.action_steps is not None and checkpoint.horizon and checkpoint.n_obs_steps:
        most = max_action_steps(int(checkpoint.horizon), int(checkpoint.n_obs_steps))
        if cfg.action_steps > most:
            raise RuntimeConfigError(f"action_steps: must be an integer in 1..{most} for this checkpoint (horizon "
                                     f"{checkpoint.horizon}, {checkpoint.n_obs_steps} observed steps), got "
                                     f"{cfg.action_steps}")
