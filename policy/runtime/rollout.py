"""Rollout runs: every requested mode on the same env seeds, inference seeds and checkpoint, in one call.

    result = run_rollouts(RolloutConfig(env="pusht", modes="max,min,adaptive,oracle,random,matched"),
                          "checkpoints/pusht_lowdim", [ClassifierSpec("cnn", clf, manifest_mapping)],
                          progress=lambda f, msg: ..., should_stop=lambda: False)

The settings are a `RolloutConfig` (policy/runtime/config.py); the things they act on (the policy or its
checkpoint folder, the classifiers, a video folder) are arguments.

Episode i of every mode starts from env seed `seed + i`; each (inference seed, env seed) pair owns its
sampler generator (policy/runtime/grouping.py), so a mode's episode is the same whatever the vector size.
`vector` environments run side by side; when one finishes, it starts the next pending episode. The result
is a JSON-ready dict (schema in docs/runtime.md), summarised by policy/runtime/results.py.
"""

from __future__ import annotations

import contextlib
import os
import re
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policy.runtime.config import (
    CheckpointInfo,
    RolloutConfig,
    RunPlan,
    RunSettings,
    check_checkpoint,
    check_horizons,
    plan_run,
)
from policy.runtime.controller import ClassifierSource, Controller, EpisodeState, OracleSource, RandomSource
from policy.runtime.errors import RolloutCancelled, RuntimeConfigError
from policy.runtime.modes import ABLATION_GRID, ModeSpec, label_histogram, matched_horizon, matched_triple
from policy.runtime.protocol import ClassifierSpec
from policy.runtime.results import RESULT_FORMAT, RESULT_VERSION, code_version, now_iso, summarise
from policy.runtime.shards import reference_stats
from policy.runtime.video import LABEL_COLOURS, caption, overlay, write_episode_video
from policy.triple import MIN_TRIPLE, Triple

Progress = Callable[[float, str], None]
ShouldStop = Callable[[], bool]
EnvFactory = Callable[[], Any]


@dataclass
class _Plan(RunPlan):
    """A configuration checked against the loaded policy and classifiers."""

    policy: Any = None
    classifiers: dict[str, ClassifierSpec] = field(default_factory=dict)
    inference_seeds: list[int] = field(default_factory=list)


def load_policy(policy: Any) -> Any:
    """A loaded policy as it is, or the SIPPolicy in checkpoint folder `policy`."""
    if policy is None or (isinstance(policy, str) and not policy):
        raise RuntimeConfigError("ckpt: give a policy checkpoint folder (or a loaded policy)")
    if not isinstance(policy, str | os.PathLike):
        return policy
    from policy.modeling_sip import CheckpointError, SIPPolicy

    try:
        return SIPPolicy.from_pretrained(policy)
    except CheckpointError as exc:
        raise RuntimeConfigError(f"ckpt: {exc}") from None


def _check(cfg: RunSettings, policy: Any, classifiers: Sequence[ClassifierSpec], env_factory: EnvFactory | None,
           modes: str | None = None, classifier_field: str = "classifiers") -> _Plan:
    infos = [spec.to_info() for spec in classifiers]
    plan = plan_run(cfg, infos, modes=modes, classifier_field=classifier_field, check_tasks=env_factory is None)
    loaded = load_policy(policy)  # after the checks that need no network
    info = CheckpointInfo.of(loaded.config)
    check_checkpoint(cfg, info, check_tasks=env_factory is None)
    check_horizons(plan, info, override=cfg.mapping is not None, classifier_field=classifier_field)
    device = cfg.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeConfigError("device: cuda asked for but no GPU is available")
    from policy.modeling_sip import with_action_steps

    loaded = with_action_steps(loaded.to(device).eval(), cfg.action_steps, RuntimeConfigError)
    return _Plan(**{f.name: getattr(plan, f.name) for f in fields(plan)}, policy=loaded,
                 classifiers={c.name: c for c in classifiers}, inference_seeds=list(cfg.inference_seeds))


def _make_envs(cfg: RunSettings, policy: Any, n: int, env_factory: EnvFactory | None = None) -> list[Any]:
    pcfg = policy.config
    image_size = pcfg.image_size if pcfg.obs_type == "image" else None

    def make() -> Any:
        if env_factory is not None:
            return env_factory()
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
                 decided: Callable[[list[dict[str, Any]]], bool] | None = None,
                 on_step: Callable[[float], None] | None = None) -> list[dict[str, Any]]:
    """Run one episode per env seed with `controller`, `len(envs)` at a time; episode records in seed order.

    `decided(records so far)` is asked after every finished episode: True ends the run there (the episodes
    still running are dropped; only finished ones are returned, in seed order). `on_step(episodes done)` is
    called after every control step with the finished episodes plus each running one's share of its step
    limit, so a long episode shows progress before it ends.
    """
    pending = deque(int(s) for s in seeds)
    video_seeds = set(list(seeds)[: len(seeds) if video_episodes is None else video_episodes]) if video_dir else set()
    running: list[EpisodeState | None] = [None] * len(envs)
    frames: dict[int, list[np.ndarray]] = {}
    meta: dict[int, dict[str, Any]] = {}
    records: dict[int, dict[str, Any]] = {}

    def finish(slot: int) -> None:
        ep = running[slot]
        assert ep is not None
        rec = _episode_record(ep, meta.pop(slot))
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
                    cov = _coverage(env)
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
                video = None
                if slot in frames:
                    log = ep.log
                    lines = caption(title, log["label"][-1], log["confidence"][-1], log["triple"][-1],
                                    log["nfe"][-1], int(ep.env.t))
                    video = (frames[slot], lines, LABEL_COLOURS.get(log["label"][-1] or "", (60, 60, 60)), video_size)
                if _play_chunk(ep, chunk, meta[slot], video):
                    finish(slot)
            if on_step is not None:
                on_step(len(records) + sum(min(1.0, ep.env.t / max(1, getattr(ep.env, "max_steps", 1000)))
                                           for ep in running if ep is not None))
    except _Decided:
        pass  # the caller has what it needs: the episodes still running are dropped
    return [records[int(s)] for s in seeds if int(s) in records]


def _coverage(env: Any) -> float | None:
    return float(env.privileged()["coverage"][0]) if env.name == "pusht" else None


def _episode_record(ep: EpisodeState, m: Mapping[str, Any]) -> dict[str, Any]:
    """One finished episode's record (docs/runtime.md, the result schema): outcome, steps, costs, its log."""
    log = ep.log
    return {
        "seed": ep.seed, "sample_seed": ep.sample_seed, "success": bool(m["success"]),
        "steps": int(ep.env.t), "max_coverage": m["max_cov"], "final_coverage": m["final_cov"],
        "calls": len(log["nfe"]), "nfe": int(sum(log["nfe"])),
        "policy_s": float(sum(log["policy_s"])), "classifier_s": float(sum(log["classifier_s"])),
        "frame_s": float(sum(log["frame_s"])), "sim_s": float(sum(log["sim_s"])),
        "labels": label_histogram(log["label"]), "video": None, "log": log,
    }


def _play_chunk(ep: EpisodeState, chunk: Any, m: dict[str, Any], video: tuple | None) -> bool:
    """Execute one call's actions in the episode's env (coverage and success into `m`, captioned frames into
    `video` = (frames, caption lines, colour, size) when filmed); True when the episode ended."""
    env = ep.env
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
        if video is not None:
            frames, lines, colour, size = video
            frames.append(overlay(env.render(size), lines, colour))
        if done:
            m["success"] = bool(info.get("success", env.success))
            break
    ep.log["sim_s"][-1] = sim
    return done


class _Decided(Exception):
    """Internal: the caller's `decided` answered True."""


def _controller(cfg: RolloutConfig, plan: _Plan, mode: ModeSpec, triple: Triple | None = None,
                histogram: Mapping[str, float] | None = None) -> Controller:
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


DERIVED_KINDS = ("random", "matched")  # modes that follow a reference mode's labels or NFE


def _derived(cfg: RolloutConfig, plan: _Plan, mode: ModeSpec, stats: Mapping[str, Any],
             ) -> tuple[Triple | None, dict[str, float] | None, dict[str, Any]]:
    """random: the reference's label histogram; matched: the triple nearest its mean NFE per call, at the
    reference's mean actions per call (a mapping's horizons change its calls per episode, so NFE per episode
    compares fairly only at the same call rate). A `matched_candidates` triple with its own horizon keeps it."""
    if mode.kind == "random":
        histogram = dict(stats["labels"])
        return mode.triple, histogram, {"label_histogram": histogram}
    mean_nfe = stats["nfe"] / max(stats["calls"], 1)
    # the mapping's triples without their horizons: the horizon is the reference's, set below
    defaults = (*ABLATION_GRID, *_reference_mapping(plan, mode).values(), MIN_TRIPLE, plan.max_triple)
    pool = [Triple.parse(t) for t in cfg.matched_candidates] if cfg.matched_candidates else [t.sampler for t in defaults]
    pool = [t for t in pool if t.nfe <= plan.max_triple.nfe] or pool
    chosen, actions = matched_triple(mean_nfe, pool), stats.get("actions")
    if not chosen.action_steps:
        chosen = chosen.with_action_steps(matched_horizon(stats["calls"], actions, plan.policy.config.n_action_steps))
    per_call = actions / stats["calls"] if actions is not None and stats["calls"] else None
    return chosen, None, {"reference_mean_nfe_per_call": mean_nfe, "reference_actions_per_call": per_call}


def run_rollouts(config: RolloutConfig | Mapping[str, Any], policy: Any,
                 classifiers: Sequence[ClassifierSpec] = (), *, video_dir: str | os.PathLike[str] | None = None,
                 env_factory: EnvFactory | None = None, progress: Progress | None = None,
                 should_stop: ShouldStop | None = None, phase: str = "all",
                 references: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Run every mode of `config` and return the result dict (see docs/runtime.md for its schema).

    `policy`: a loaded policy or its checkpoint folder; `classifiers`: one adaptive mode each; `video_dir`:
    where episode videos go (none without it); `env_factory`: builds the environments instead of make_env
    (tests). `progress(fraction, message)` is called after every episode; `should_stop()` before every
    control step (True: RolloutCancelled is raised, nothing is returned). Bad settings raise
    RuntimeConfigError naming the field.

    Shards (policy/runtime/shards.py) run a run in two phases: `phase="base"` runs every mode but random and
    matched (the result's `derived` lists those, with their references); `phase="derived"` runs only them,
    from `references` (mode name -> `reference_stats` of its pooled episodes) instead of this run's episodes.
    """
    cfg = RolloutConfig.parse(config)
    if phase not in ("all", "base", "derived"):
        raise RuntimeConfigError(f"phase: {phase!r} is not all, base or derived")
    plan = _check(cfg, policy, classifiers, env_factory)
    derived = _select_phase(plan, phase, references)
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    seeds = list(range(cfg.seed, cfg.seed + cfg.episodes))
    video_dir = Path(video_dir) if video_dir else None
    if video_dir is not None:
        video_dir.mkdir(parents=True, exist_ok=True)
    counter = _Counter(progress or (lambda fraction, message: None),
                       len(plan.modes) * len(plan.inference_seeds) * len(seeds))
    mode_results: dict[str, dict[str, Any]] = {}
    counter.tell(0.0, f"starting {min(cfg.vector, cfg.episodes)} {cfg.env} environments")
    envs = _make_envs(cfg, plan.policy, min(cfg.vector, cfg.episodes), env_factory)
    started = time.perf_counter()
    try:
        for mode in plan.modes:
            stats = None
            if mode.kind in DERIVED_KINDS:
                ref = mode.reference or ""
                stats = (references or {}).get(ref) if phase == "derived" else None
                if stats is None:
                    stats = reference_stats(mode_results[ref]["episodes"])
            mode_results[mode.name] = _run_mode(cfg, plan, mode, stats, envs, seeds, video_dir, counter,
                                                should_stop)
    finally:
        for env in envs:
            with contextlib.suppress(Exception):  # best effort: the results are in memory already
                env.close()
    counter.tell(1.0, f"{len(plan.modes)} mode(s) x {len(seeds)} episodes x {len(plan.inference_seeds)} "
                      "inference seed(s) done")
    result = _result_document(cfg, plan, policy, classifiers, seeds, len(envs), video_dir, mode_results,
                              time.perf_counter() - started)
    if phase != "all":
        result["phase"] = phase
        result["derived"] = derived if phase == "base" else {}
    result["summary"] = summarise(result)
    counter.tell(1.0, "done")
    return result


def _select_phase(plan: _Plan, phase: str, references: Mapping[str, Any] | None) -> dict[str, str | None]:
    """Keep the modes of `phase` in `plan`; returns every derived mode's reference (for a base phase)."""
    derived = {m.name: m.reference for m in plan.modes if m.kind in DERIVED_KINDS}
    if phase == "base":
        plan.modes = [m for m in plan.modes if m.kind not in DERIVED_KINDS]
    elif phase == "derived":
        plan.modes = [m for m in plan.modes if m.kind in DERIVED_KINDS]
        missing = sorted({str(m.reference) for m in plan.modes} - set(references or {}))
        if missing:
            raise RuntimeConfigError(f"references: the derived phase needs the stats of {', '.join(missing)}")
    return derived


@dataclass
class _Counter:
    """Episodes finished over the whole run, for the progress fraction (it never goes back)."""

    tell: Progress
    total: int
    done: int = 0


def _run_mode(cfg: RolloutConfig, plan: _Plan, mode: ModeSpec, stats: Mapping[str, Any] | None,
              envs: Sequence[Any], seeds: list[int], video_dir: Path | None, counter: _Counter,
              should_stop: ShouldStop | None) -> dict[str, Any]:
    """Every episode of one mode (each inference seed over every env seed) and its result entry; `stats`:
    the reference's `reference_stats` for a random or matched mode."""
    triple, histogram = (plan.max_triple if mode.kind == "max" else mode.triple), None
    ref_summary: dict[str, Any] = {}
    if stats is not None:
        triple, histogram, ref_summary = _derived(cfg, plan, mode, stats)
    controller = _controller(cfg, plan, mode, triple, histogram)
    t_mode = time.perf_counter()
    episodes: list[dict[str, Any]] = []
    for si, sample_seed in enumerate(plan.inference_seeds):
        # one message per finished episode (each is a log line), reported with the fraction after every
        # control step: finished episodes plus the running ones' shares (so it never goes back)
        where = f"{mode.title}, inference seed {sample_seed}"
        status = [f"{where}: episodes 1-{min(len(envs), len(seeds))} of {len(seeds)} running"]
        base = counter.done
        counter.tell(base / counter.total, status[0])

        def on_episode(rec: dict[str, Any], _where: str = where, _status: list[str] = status,
                       _b: int = base) -> None:
            counter.done += 1
            _status[0] = (f"{_where}: episode {counter.done - _b} of {len(seeds)} done (seed {rec['seed']}, "
                          f"{'success' if rec['success'] else 'failure'})")

        def on_step(done: float, _b: int = base, _status: list[str] = status) -> None:
            counter.tell(min(counter.total, _b + done) / counter.total, _status[0])

        episodes += run_episodes(
            controller, envs, seeds, sample_seed, title=mode.title,
            video_dir=video_dir if si == 0 else None, video_size=cfg.video_size,
            video_episodes=cfg.video_episodes, video_prefix=f"{_slug(mode.name)}_s{sample_seed}_",
            on_episode=on_episode, should_stop=should_stop, on_step=on_step)
    mapping = None if controller.source is None else {k: str(v) for k, v in controller.mapping.items()}
    return {
        "name": mode.name, "kind": mode.kind, "title": mode.title,
        "triple": str(controller.fixed) if controller.fixed is not None else None,
        "classifier": mode.classifier, "reference": mode.reference, "mapping": mapping,
        **ref_summary, "wall_s": time.perf_counter() - t_mode, "episodes": episodes,
    }


def _result_document(cfg: RolloutConfig, plan: _Plan, policy: Any, classifiers: Sequence[ClassifierSpec],
                     seeds: list[int], vector: int, video_dir: Path | None,
                     mode_results: dict[str, dict[str, Any]], wall_s: float) -> dict[str, Any]:
    """The rollout result (format RESULT_FORMAT), before its summary."""
    ckpt = str(policy) if isinstance(policy, str | os.PathLike) else None
    pcfg = plan.policy.config
    return {
        "format": RESULT_FORMAT,
        "format_version": RESULT_VERSION,
        "created_at": now_iso(),
        "code_version": code_version(),
        "env": cfg.env,
        "config": {**cfg.model_dump(mode="json"), "ckpt": ckpt, "classifiers": list(plan.classifiers),
                   "video_dir": str(video_dir) if video_dir is not None else None},
        "checkpoint": {"path": ckpt, "task": pcfg.task, "obs_type": pcfg.obs_type,
                       "interpolant": pcfg.interpolant, "target": pcfg.target,
                       "action_steps": pcfg.n_action_steps, "horizon": pcfg.horizon,
                       "parameters": int(sum(p.numel() for p in plan.policy.parameters()))},
        "classifiers": [c.describe() for c in classifiers],
        "seeds": {"env": seeds, "sample_seeds": plan.inference_seeds},  # the results' key (format 1)
        "mapping": {k: str(v) for k, v in plan.run_mapping.items()},
        "max_triple": str(plan.max_triple),
        "options": {"confidence_threshold": cfg.confidence_threshold, "smoothing": cfg.smoothing, "hold": cfg.hold,
                    "hold_up": cfg.hold_up, "frame_size": cfg.frame_size, "batched": cfg.batched,
                    **plan.escalation()},
        "torch_threads": torch.get_num_threads(),
        "device": str(next(plan.policy.parameters()).device),
        "vector": vector,
        "wall_s": wall_s,
        "order": [m.name for m in plan.modes],
        "modes": mode_results,
        "video_dir": str(video_dir) if video_dir is not None else None,
    }
