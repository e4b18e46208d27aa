"""Rollout runs: every requested mode on the same env seeds, inference seeds and checkpoint, in one call.

    result = run_rollouts(RolloutConfig(env="pusht", ckpt="checkpoints/pusht_lowdim",
                                        classifiers=[ClassifierSpec("cnn", clf, manifest_mapping)],
                                        modes="max,min,adaptive,oracle,random,matched"),
                          progress=lambda f, msg: ..., should_stop=lambda: False)

Episode i of every mode starts from env seed `seed + i`; each (inference seed, env seed) pair owns its
sampler generator (policy/runtime/grouping.py), so a mode's episode is the same whatever the vector size.
`vector` environments run side by side; when one finishes, it starts the next pending episode. The result
is a JSON-ready dict (schema in docs/runtime.md), summarised by policy/runtime/results.py.
"""

from __future__ import annotations

import contextlib
import re
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policy.runtime.controller import (
    ClassifierSource,
    Controller,
    EpisodeState,
    OracleSource,
    RandomSource,
    check_escalate,
    parse_escalate,
)
from policy.runtime.errors import RolloutCancelled, RuntimeConfigError
from policy.runtime.modes import (
    ABLATION_GRID,
    ModeSpec,
    label_histogram,
    matched_triple,
    max_triple_of,
    parse_modes,
)
from policy.runtime.protocol import ClassifierSpec
from policy.runtime.results import RESULT_FORMAT, RESULT_VERSION, code_version, now_iso, summarise
from policy.runtime.smoothing import SMOOTHING
from policy.runtime.video import LABEL_COLOURS, caption, overlay, write_episode_video
from policy.triple import MIN_TRIPLE, PAPER_MAPPING, Triple, TripleError, parse_mapping

Progress = Callable[[float, str], None]
ShouldStop = Callable[[], bool]
DEFAULT_MODES = "max,min,adaptive,oracle,random,matched"


@dataclass
class RolloutConfig:
    """Everything a rollout run needs. `to_dict()` is what the results store (no loaded objects)."""

    env: str = "pusht"
    ckpt: str | None = None  # a policy checkpoint folder, or pass a loaded `policy`
    policy: Any = None
    classifiers: list[ClassifierSpec] = field(default_factory=list)
    modes: str | list[str] = DEFAULT_MODES
    episodes: int = 50
    seed: int = 100000
    sample_seeds: list[int] = field(default_factory=lambda: [0])  # inference seeds: the spread is across these
    vector: int = 8
    mapping: dict[str, str] | None = None  # replaces every classifier's mapping (and the run's) for this run
    max_triple: str | None = None  # default: the most expensive triple of the run's mapping
    confidence_threshold: float | None = None  # below it: the costlier triple of the top two labels
    smoothing: str = "none"  # none | grammar | hysteresis | grammar+hysteresis
    hold: int = 2  # hysteresis: control steps a new label must persist
    hold_up: int | None = None  # hysteresis for a costlier label (default: hold)
    # adaptive modes: a label kept more than n control steps in a row gets escalate_triple (default: max)
    escalate: dict[str, int] | str | None = None
    escalate_triple: str | None = None
    frame_size: int = 96  # the classifier's frame is rendered at this size (its preprocessing resizes)
    batched: bool = True  # group episodes by triple (False: one policy call per episode)
    matched_candidates: list[str] | None = None  # default: the ablation grid plus the mapping's triples
    max_steps: int | None = None  # override the task's step limit
    action_steps: int | None = None  # actions executed per policy call (default: the checkpoint's n_action_steps)
    video_dir: str | None = None
    video_size: int = 256
    video_episodes: int | None = None  # per mode, first inference seed only; None: all of them
    record_phase: bool = True  # log the oracle phase at every control step (all modes)
    threads: int | None = None
    device: str = "cpu"  # cpu | cuda | auto
    env_factory: Callable[[], Any] | None = None  # tests: build environments without make_env

    def to_dict(self) -> dict[str, Any]:
        skip = {"policy", "classifiers", "env_factory"}
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in skip}
        out["classifiers"] = [c.name for c in self.classifiers]
        return out

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | RolloutConfig) -> RolloutConfig:
        if isinstance(data, RolloutConfig):
            return data
        if not isinstance(data, Mapping):
            raise RuntimeConfigError("rollout config: expected an object of settings")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise RuntimeConfigError(f"rollout config: unknown field(s) {', '.join(unknown)}")
        data = dict(data)
        if "classifiers" in data:
            data["classifiers"] = [c if isinstance(c, ClassifierSpec) else ClassifierSpec(**c)
                                   for c in data["classifiers"]]
        return cls(**data)


def _int(value: Any, name: str, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < lo:
        raise RuntimeConfigError(f"{name}: must be an integer >= {lo}, got {value!r}")
    return int(value)


def _triple(value: Any, name: str) -> Triple:
    try:
        return Triple.parse(value)
    except TripleError as exc:
        raise RuntimeConfigError(f"{name}: {exc}") from None


def _mapping(value: Any, name: str) -> dict[str, Triple]:
    try:
        return parse_mapping(value)
    except TripleError as exc:
        raise RuntimeConfigError(f"{name}: {exc}") from None


@dataclass
class _Plan:
    """A checked configuration: the loaded policy, mappings, mode list."""

    cfg: RolloutConfig
    policy: Any
    modes: list[ModeSpec]
    run_mapping: dict[str, Triple]
    max_triple: Triple
    clf_mappings: dict[str, dict[str, Triple]]
    classifiers: dict[str, ClassifierSpec]
    sample_seeds: list[int]
    escalate: dict[str, int] = field(default_factory=dict)
    escalate_triple: Triple | None = None

    def escalation(self) -> dict[str, Any]:
        """The escalation as results and evidence store it (both None when off)."""
        on = bool(self.escalate)
        return {"escalate": dict(self.escalate) if on else None,
                "escalate_triple": str(self.escalate_triple) if on else None}


def _check(cfg: RolloutConfig) -> _Plan:
    _int(cfg.episodes, "episodes", 1)
    _int(cfg.seed, "seed", 0)
    _int(cfg.vector, "vector", 1)
    _int(cfg.frame_size, "frame_size", 8)
    _int(cfg.video_size, "video_size", 16)
    if cfg.max_steps is not None:
        _int(cfg.max_steps, "max_steps", 1)
    if cfg.video_episodes is not None:
        _int(cfg.video_episodes, "video_episodes", 0)
    seeds = list(cfg.sample_seeds) if isinstance(cfg.sample_seeds, list | tuple) else [cfg.sample_seeds]
    if not seeds:
        raise RuntimeConfigError("sample_seeds: give at least one inference seed")
    seeds = [_int(s, "sample_seeds", 0) for s in seeds]
    if len(set(seeds)) != len(seeds):
        raise RuntimeConfigError(f"sample_seeds: repeated seeds in {seeds}")
    if cfg.smoothing not in SMOOTHING:
        raise RuntimeConfigError(f"smoothing: {cfg.smoothing!r} is not one of {', '.join(SMOOTHING)}")
    names = [c.name for c in cfg.classifiers]
    if len(set(names)) != len(names):
        raise RuntimeConfigError(f"classifiers: names must differ, got {names}")
    for n in names:
        if not n or not re.fullmatch(r"[\w.\-]+", n):
            raise RuntimeConfigError(f"classifiers: name {n!r} must be letters, digits, '.', '-' or '_'")
    override = _mapping(cfg.mapping, "mapping") if cfg.mapping is not None else None
    clf_mappings: dict[str, dict[str, Triple]] = {}
    for spec in cfg.classifiers:
        own = spec.check()
        if override is not None:
            missing = [c for c in spec.classifier.classes if c not in override]
            if missing:
                raise RuntimeConfigError(f"mapping: no triple for classifier {spec.name!r}'s classes {missing}")
        clf_mappings[spec.name] = override if override is not None else own
        if cfg.env_factory is None and spec.env and spec.env != cfg.env:
            raise RuntimeConfigError(f"classifier {spec.name!r}: it learned from {spec.env!r} frames, this run is "
                                     f"on {cfg.env!r} (train one on {cfg.env} frames, or pick the matching task)")
    if override is not None:
        run_mapping = override
    elif cfg.classifiers:
        run_mapping = clf_mappings[cfg.classifiers[0].name]
    else:
        run_mapping = parse_mapping(PAPER_MAPPING)
    max_triple = _triple(cfg.max_triple, "max_triple") if cfg.max_triple is not None else max_triple_of(run_mapping)
    escalate = parse_escalate(cfg.escalate)
    for name, mapping in clf_mappings.items():
        check_escalate(escalate, list(mapping), f"the mapping of classifier {name!r}")
    escalate_triple = (_triple(cfg.escalate_triple, "escalate_triple") if cfg.escalate_triple is not None
                       else max_triple)
    modes = parse_modes(cfg.modes, names)
    if cfg.matched_candidates is not None:
        if not cfg.matched_candidates:
            raise RuntimeConfigError("matched_candidates: give at least one triple")
        for i, t in enumerate(cfg.matched_candidates):
            _triple(t, f"matched_candidates[{i}]")
    if cfg.policy is None and not cfg.ckpt:
        raise RuntimeConfigError("ckpt: give a policy checkpoint folder")
    policy = cfg.policy
    if policy is None:
        from policy.modeling_sip import CheckpointError, SIPPolicy

        try:
            policy = SIPPolicy.from_pretrained(cfg.ckpt)
        except CheckpointError as exc:
            raise RuntimeConfigError(f"ckpt: {exc}") from None
    task = getattr(policy.config, "task", "unknown")
    if cfg.env_factory is None and task not in ("unknown", cfg.env):
        raise RuntimeConfigError(f"ckpt: the checkpoint was trained on {task!r}, not {cfg.env!r}")
    device = cfg.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda") and not str(device).startswith("cuda:"):
        raise RuntimeConfigError(f"device: {cfg.device!r} is not cpu, cuda or auto")
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeConfigError("device: cuda asked for but no GPU is available")
    from policy.modeling_sip import with_action_steps

    policy = with_action_steps(policy.to(device).eval(), cfg.action_steps, RuntimeConfigError)
    return _Plan(cfg, policy, modes, run_mapping, max_triple, clf_mappings,
                 {c.name: c for c in cfg.classifiers}, seeds, escalate, escalate_triple)


def _make_envs(cfg: RolloutConfig, policy: Any, n: int) -> list[Any]:
    pcfg = policy.config
    image_size = pcfg.image_size if pcfg.obs_type == "image" else None

    def make() -> Any:
        if cfg.env_factory is not None:
            return cfg.env_factory()
        from policy.envs import TaskError, make_env

        kw: dict[str, Any] = {"image_size": image_size}
        if cfg.max_steps is not None:
            kw["max_steps"] = cfg.max_steps
        try:
            return make_env(cfg.env, **kw)
        except TaskError as exc:
            raise RuntimeConfigError(f"env: {exc}") from None

    envs = [make() for _ in range(n)]
    e = envs[0]
    if e.state_dim != pcfg.state_dim or e.action_dim != pcfg.action_dim:
        for env in envs:
            env.close()
        raise RuntimeConfigError(f"env {cfg.env}: state/action dims {e.state_dim}/{e.action_dim} do not match "
                                 f"the checkpoint's {pcfg.state_dim}/{pcfg.action_dim}")
    return envs


def _slug(name: str) -> str:
    return re.sub(r"[^\w.\-]+", "_", name)


def run_episodes(controller: Controller, envs: Sequence[Any], seeds: Sequence[int], sample_seed: int, *,
                 title: str = "", video_dir: Path | None = None, video_size: int = 256,
                 video_episodes: int | None = None, video_prefix: str = "",
                 on_episode: Callable[[dict[str, Any]], None] | None = None,
                 should_stop: ShouldStop | None = None,
                 decided: Callable[[list[dict[str, Any]]], bool] | None = None) -> list[dict[str, Any]]:
    """Run one episode per env seed with `controller`, `len(envs)` at a time; episode records in seed order.

    `decided(records so far)` is asked after every finished episode: True ends the run there (the episodes
    still running are dropped; only finished ones are returned, in seed order).
    """
    pending = deque(int(s) for s in seeds)
    video_seeds = set(list(seeds)[: len(seeds) if video_episodes is None else video_episodes]) if video_dir else set()
    running: list[EpisodeState | None] = [None] * len(envs)
    frames: dict[int, list[np.ndarray]] = {}
    meta: dict[int, dict[str, Any]] = {}
    records: dict[int, dict[str, Any]] = {}

    def coverage(env: Any) -> float | None:
        if env.name != "pusht":
            return None
        return float(env.privileged()["coverage"][0])

    def finish(slot: int) -> None:
        ep = running[slot]
        assert ep is not None
        m = meta.pop(slot)
        log = ep.log
        rec = {
            "seed": ep.seed, "sample_seed": ep.sample_seed, "success": bool(m["success"]),
            "steps": int(ep.env.t), "max_coverage": m["max_cov"], "final_coverage": m["final_cov"],
            "calls": len(log["nfe"]), "nfe": int(sum(log["nfe"])),
            "policy_s": float(sum(log["policy_s"])), "classifier_s": float(sum(log["classifier_s"])),
            "frame_s": float(sum(log["frame_s"])), "sim_s": float(sum(log["sim_s"])),
            "labels": label_histogram(log["label"]), "video": None, "log": log,
        }
        if slot in frames:
            name = (f"{video_prefix}seed{ep.seed}_{'success' if rec['success'] else 'fail'}.mp4")
            assert video_dir is not None
            write_episode_video(frames.pop(slot), video_dir / name, int(getattr(ep.env, "fps", 10)))
            rec["video"] = name
        records[ep.seed] = rec
        running[slot] = None
        if on_episode is not None:
            on_episode(rec)
        if decided is not None and decided(list(records.values())):
            raise _Decided

    try:
        while True:
            for slot, env in enumerate(envs):
                while running[slot] is None and pending:
                    seed = pending.popleft()
                    ep = controller.start(env, seed, sample_seed)
                    running[slot] = ep
                    cov = coverage(env)
                    meta[slot] = {"success": bool(env.success), "max_cov": cov, "final_cov": cov}
                    if seed in video_seeds:
                        frames[slot] = [env.render(video_size)]
                    if env.success:  # solved at reset: nothing to do
                        finish(slot)
            active = [(slot, ep) for slot, ep in enumerate(running) if ep is not None]
            if not active:
                break
            if should_stop is not None and should_stop():
                raise RolloutCancelled(f"{title}: cancelled")
            chunks = controller.step([ep for _, ep in active])
            for (slot, ep), chunk in zip(active, chunks, strict=True):
                env, m, log = ep.env, meta[slot], ep.log
                lines = None
                if slot in frames:
                    conf = log["confidence"][-1]
                    lines = caption(title, log["label"][-1], conf, log["triple"][-1], log["nfe"][-1], int(env.t))
                    colour = LABEL_COLOURS.get(log["label"][-1] or "", (60, 60, 60))
                sim = 0.0
                done = False
                for a in chunk:
                    t0 = time.perf_counter()
                    obs, _, done, info = env.step(a)
                    sim += time.perf_counter() - t0
                    ep.push(obs)
                    if "coverage" in info:
                        c = float(info["coverage"])
                        m["final_cov"] = c
                        m["max_cov"] = c if m["max_cov"] is None else max(m["max_cov"], c)
                    if lines is not None:
                        frames[slot].append(overlay(env.render(video_size), lines, colour))
                    if done:
                        m["success"] = bool(info.get("success", env.success))
                        break
                log["sim_s"][-1] = sim
                if done:
                    finish(slot)
    except _Decided:
        pass  # the caller has what it needs: the episodes still running are dropped
    return [records[int(s)] for s in seeds if int(s) in records]


class _Decided(Exception):
    """Internal: the caller's `decided` answered True."""


def _controller(plan: _Plan, mode: ModeSpec, triple: Triple | None = None,
                histogram: Mapping[str, float] | None = None) -> Controller:
    cfg = plan.cfg
    common = {"max_triple": plan.max_triple, "batched": cfg.batched, "record_phase": cfg.record_phase}
    if mode.kind in ("max", "min", "fixed", "matched"):
        fixed = triple or {"max": plan.max_triple, "min": MIN_TRIPLE}.get(mode.kind) or mode.triple
        return Controller(plan.policy, fixed=fixed, **common)
    if mode.kind == "adaptive":
        spec = plan.classifiers[mode.classifier or ""]
        return Controller(plan.policy, source=ClassifierSource(spec.classifier, cfg.frame_size),
                          mapping=plan.clf_mappings[spec.name], confidence_threshold=cfg.confidence_threshold,
                          smoothing=cfg.smoothing, hold=cfg.hold, hold_up=cfg.hold_up, escalate=plan.escalate,
                          escalate_triple=plan.escalate_triple, **common)
    if mode.kind == "oracle":
        return Controller(plan.policy, source=OracleSource(), mapping=plan.run_mapping, **common)
    assert histogram is not None
    return Controller(plan.policy, source=RandomSource(histogram), mapping=_reference_mapping(plan, mode), **common)


def _reference_mapping(plan: _Plan, mode: ModeSpec) -> dict[str, Triple]:
    ref = mode.reference or ""
    if ref.startswith("adaptive:"):
        return plan.clf_mappings[ref.partition(":")[2]]
    return plan.run_mapping


def run_rollouts(config: RolloutConfig | Mapping[str, Any], progress: Progress | None = None,
                 should_stop: ShouldStop | None = None) -> dict[str, Any]:
    """Run every mode of `config` and return the result dict (see docs/runtime.md for its schema).

    `progress(fraction, message)` is called after every episode; `should_stop()` before every control step
    (True: RolloutCancelled is raised, nothing is returned). Bad settings raise RuntimeConfigError.
    """
    cfg = RolloutConfig.from_mapping(config)
    plan = _check(cfg)
    if cfg.threads is not None:
        torch.set_num_threads(_int(cfg.threads, "threads", 1))
    tell = progress or (lambda fraction, message: None)
    seeds = list(range(cfg.seed, cfg.seed + cfg.episodes))
    video_dir = Path(cfg.video_dir) if cfg.video_dir else None
    if video_dir is not None:
        video_dir.mkdir(parents=True, exist_ok=True)
    total = len(plan.modes) * len(plan.sample_seeds) * len(seeds)
    done_units = 0
    mode_results: dict[str, dict[str, Any]] = {}
    envs = _make_envs(cfg, plan.policy, min(cfg.vector, cfg.episodes))
    started = time.perf_counter()
    try:
        for mode in plan.modes:
            triple, histogram = mode.triple, None
            if mode.kind == "max":
                triple = plan.max_triple
            ref_summary: dict[str, Any] = {}
            if mode.kind in ("random", "matched"):
                ref = mode_results[mode.reference or ""]
                episodes_ref = ref["episodes"]
                labels = [lab for e in episodes_ref for lab in e["log"]["label"]]
                calls = sum(e["calls"] for e in episodes_ref)
                mean_nfe = sum(e["nfe"] for e in episodes_ref) / max(calls, 1)
                if mode.kind == "random":
                    histogram = label_histogram(labels)
                    ref_summary = {"label_histogram": histogram}
                else:
                    pool = ([_triple(t, "matched_candidates") for t in cfg.matched_candidates]
                            if cfg.matched_candidates else [*ABLATION_GRID, *_reference_mapping(plan, mode).values(),
                                                            MIN_TRIPLE, plan.max_triple])
                    pool = [t for t in pool if t.nfe <= plan.max_triple.nfe] or pool
                    triple = matched_triple(mean_nfe, pool)
                    ref_summary = {"reference_mean_nfe_per_call": mean_nfe}
            controller = _controller(plan, mode, triple, histogram)
            t_mode = time.perf_counter()
            episodes: list[dict[str, Any]] = []
            for si, sample_seed in enumerate(plan.sample_seeds):
                def on_episode(rec: dict[str, Any], _mode: ModeSpec = mode, _s: int = sample_seed) -> None:
                    nonlocal done_units
                    done_units += 1
                    tell(done_units / total, f"{_mode.title}, inference seed {_s}: episode seed {rec['seed']} "
                                             f"{'success' if rec['success'] else 'failure'}")

                episodes += run_episodes(
                    controller, envs, seeds, sample_seed, title=mode.title,
                    video_dir=video_dir if si == 0 else None, video_size=cfg.video_size,
                    video_episodes=cfg.video_episodes, video_prefix=f"{_slug(mode.name)}_s{sample_seed}_",
                    on_episode=on_episode, should_stop=should_stop)
            mapping = None if controller.source is None else {k: str(v) for k, v in controller.mapping.items()}
            mode_results[mode.name] = {
                "name": mode.name, "kind": mode.kind, "title": mode.title,
                "triple": str(controller.fixed) if controller.fixed is not None else None,
                "classifier": mode.classifier, "reference": mode.reference, "mapping": mapping,
                **ref_summary, "wall_s": time.perf_counter() - t_mode, "episodes": episodes,
            }
    finally:
        for env in envs:
            with contextlib.suppress(Exception):  # best effort: the results are in memory already
                env.close()
    pcfg = plan.policy.config
    result = {
        "format": RESULT_FORMAT,
        "format_version": RESULT_VERSION,
        "created_at": now_iso(),
        "code_version": code_version(),
        "env": cfg.env,
        "config": cfg.to_dict(),
        "checkpoint": {"path": str(cfg.ckpt) if cfg.ckpt else None, "task": pcfg.task, "obs_type": pcfg.obs_type,
                       "interpolant": pcfg.interpolant, "target": pcfg.target,
                       "action_steps": pcfg.n_action_steps, "horizon": pcfg.horizon,
                       "parameters": int(sum(p.numel() for p in plan.policy.parameters()))},
        "classifiers": [c.describe() for c in cfg.classifiers],
        "seeds": {"env": seeds, "sample_seeds": plan.sample_seeds},
        "mapping": {k: str(v) for k, v in plan.run_mapping.items()},
        "max_triple": str(plan.max_triple),
        "options": {"confidence_threshold": cfg.confidence_threshold, "smoothing": cfg.smoothing, "hold": cfg.hold,
                    "hold_up": cfg.hold_up, "frame_size": cfg.frame_size, "batched": cfg.batched,
                    **plan.escalation()},
        "torch_threads": torch.get_num_threads(),
        "device": str(next(plan.policy.parameters()).device),
        "vector": len(envs),
        "wall_s": time.perf_counter() - started,
        "order": [m.name for m in plan.modes],
        "modes": mode_results,
        "video_dir": str(video_dir) if video_dir is not None else None,
    }
    result["summary"] = summarise(result)
    tell(1.0, "done")
    return result
