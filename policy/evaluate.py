"""Closed-loop evaluation of a policy checkpoint at one fixed triple (the community protocol).

Episode i starts from env seed `seed + i` (Push-T seeds 100000.. are Diffusion Policy's test states).
`vector` environments run in lockstep and share one batched policy call per control step; the policy is
called with the last n_obs_steps observations (the first observation repeated at the start) and its
n_action_steps actions are executed before the next call, or until the episode ends.

Reported: success rate (Push-T: coverage > 0.95 within 300 steps, the task's own rule) with a Wilson 95%
interval, mean max coverage (Push-T), and compute: per policy call the NFE and wall time (median, p95; a
call serves a whole batch), and per episode the number of calls it took part in, its NFE total (the NFE of
those calls: what one sample cost) and its share of policy wall time (each batched call's time divided by
its batch size). All randomness of the sampler comes from one torch generator seeded with `sample_seed`, so
results repeat for the same (seed, episodes, vector, sample_seed).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policy.atomic import atomic_path
from policy.modeling_sip import with_action_steps
from policy.run_config import EvalConfig, EvaluationError
from policy.triple import Triple

Progress = Callable[[float, str], None]


@dataclass
class EpisodeRecord:
    seed: int
    success: bool
    steps: int
    max_coverage: float | None
    final_coverage: float | None
    calls: int = 0
    nfe: int = 0
    policy_wall_s: float = 0.0
    video: str | None = None


@dataclass
class _Slot:
    env: Any
    record: EpisodeRecord
    history: dict[str, list[np.ndarray]] = field(default_factory=dict)
    frames: list[np.ndarray] = field(default_factory=list)
    done: bool = False


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_difference_interval(both: int, only_a: int, only_b: int, neither: int,
                               z: float = 1.96) -> tuple[float, float]:
    """Interval (95% at the default z) of p_a - p_b for two success rates on the SAME episodes (paired).

    Newcombe's square-and-add score interval for paired data (Stat. Med. 17, 2635-2650, 1998, without
    continuity correction): the Wilson limits of the two marginal rates, combined with the correlation of the
    paired outcomes. Modes of one rollout run share env and inference seeds, so pairing removes the
    episode-to-episode variation they share; an unpaired interval of the difference is much wider.
    """
    n = both + only_a + only_b + neither
    if n == 0:
        return -1.0, 1.0
    pa, pb = (both + only_a) / n, (both + only_b) / n
    la, ua = wilson_interval(both + only_a, n, z)
    lb, ub = wilson_interval(both + only_b, n, z)
    margins = (both + only_a) * (only_b + neither) * (both + only_b) * (only_a + neither)
    phi = (both * neither - only_a * only_b) / math.sqrt(margins) if margins > 0 else 0.0
    lower = math.sqrt(max(0.0, (pa - la) ** 2 - 2 * phi * (pa - la) * (ub - pb) + (ub - pb) ** 2))
    upper = math.sqrt(max(0.0, (ua - pa) ** 2 - 2 * phi * (ua - pa) * (pb - lb) + (pb - lb) ** 2))
    return max(-1.0, pa - pb - lower), min(1.0, pa - pb + upper)


def mcnemar_exact_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: under 'no difference' each discordant pair goes either way with 1/2."""
    k, m = min(only_a, only_b), only_a + only_b
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, i) for i in range(k + 1)) / 2.0 ** m
    return min(1.0, 2.0 * tail)


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if values else None


def write_video(frames: list[np.ndarray], path: Path, fps: int) -> None:
    """H.264 mp4 via PyAV, written under a temporary name and renamed."""
    import av

    if not frames:
        raise EvaluationError(f"{path}: no frames to write")
    h, w = frames[0].shape[:2]
    with atomic_path(path) as tmp, av.open(str(tmp), mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=int(fps))
        stream.width, stream.height = w - w % 2, h - h % 2
        stream.pix_fmt = "yuv420p"
        for img in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img[: stream.height, : stream.width]),
                                               format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _history_batch(slots: list[_Slot], keys: list[str]) -> dict[str, np.ndarray]:
    return {k: np.stack([np.stack(s.history[k]) for s in slots]) for k in keys}


@dataclass
class _Loop:
    """What every episode group of one evaluation shares: the policy, the triple, the observation keys, the
    sampler's generator, the video settings, and the log of policy calls."""

    policy: Any
    triple: Triple
    env_name: str
    keys: list[str]
    generator: torch.Generator
    videos: Path | None
    video_size: int
    fps: int
    calls: list[dict[str, float]] = field(default_factory=list)


def evaluate(
    policy: Any,
    config: EvalConfig | Mapping[str, Any] | str,
    *,
    video_dir: str | Path | None = None,
    progress: Progress | None = None,
    env_factory: Callable[[], Any] | None = None,
    **settings: Any,
) -> dict[str, Any]:
    """Roll out `policy` (a SIPPolicy or anything with .config and .act) and return the results as a dict.

    `config`: an EvalConfig (policy/run_config.py), a dict of its fields, or the task's name with the other
    settings as keyword arguments (`evaluate(policy, "pusht", episodes=10, triple="5:euler:ode")`); a bad
    setting raises EvaluationError naming it. `video_dir`: one mp4 per episode; `env_factory`: builds the
    environments instead of make_env.
    """
    if isinstance(config, str):
        c = EvalConfig(env=config, **settings)
    elif settings:
        raise TypeError(f"evaluate: settings {sorted(settings)} beside a configuration object")
    else:
        c = EvalConfig.parse(config)
    env_name, episodes, seed, vector, max_steps = c.env, c.episodes, c.seed, c.vector, c.max_steps
    sample_seed, video_size, triple = c.inference_seed, c.video_size, Triple.parse(c.triple)
    policy = with_action_steps(policy, c.action_steps, EvaluationError)
    cfg = policy.config
    if cfg.task not in ("unknown", env_name):
        raise EvaluationError(f"the checkpoint was trained on {cfg.task!r}, not {env_name!r}")
    keys = (["state"] if cfg.obs_type == "state" or cfg.use_state_with_image else []) + (
        ["image"] if cfg.obs_type == "image" else [])
    videos = Path(video_dir) if video_dir is not None else None
    if videos is not None:
        videos.mkdir(parents=True, exist_ok=True)
    generator = torch.Generator().manual_seed(int(sample_seed))
    n_envs = min(vector, episodes)
    envs = _make_envs(env_name, cfg, n_envs, max_steps, env_factory)
    loop = _Loop(policy, triple, env_name, keys, generator, videos, video_size, int(getattr(envs[0], "fps", 10)))
    records: list[EpisodeRecord] = []
    t_start = time.perf_counter()
    try:
        for group_start in range(0, episodes, n_envs):
            seeds = list(range(seed + group_start, seed + min(group_start + n_envs, episodes)))
            slots = [_start_episode(loop, env, s) for env, s in zip(envs, seeds, strict=False)]
            while _control_step(loop, slots):
                pass
            records.extend(_finish_episode(loop, slot) for slot in slots)
            if progress is not None:
                k = sum(r.success for r in records)
                progress(len(records) / episodes, f"{len(records)}/{episodes} episodes, {k} successes")
    finally:
        for env in envs:
            with contextlib.suppress(Exception):  # best effort: the results are already in memory
                env.close()
    return _summary(loop, records, cfg, seed=seed, episodes=episodes, n_envs=n_envs, sample_seed=int(sample_seed),
                    wall_s=time.perf_counter() - t_start)



def _make_envs(env_name: str, cfg: Any, n: int, max_steps: int | None,
               env_factory: Callable[[], Any] | None) -> list[Any]:
    """n environments (the factory's, else the registry's at the checkpoint's image size), checked against the
    checkpoint's state and action dims."""
    def make() -> Any:
        if env_factory is not None:
            return env_factory()
        from policy.envs import make_env

        kwargs = {"image_size": cfg.image_size if cfg.obs_type == "image" else None}
        if max_steps is not None:
            kwargs["max_steps"] = max_steps
        return make_env(env_name, **kwargs)

    envs = [make() for _ in range(n)]
    if envs[0].state_dim != cfg.state_dim or envs[0].action_dim != cfg.action_dim:
        raise EvaluationError(f"{env_name}: state/action dims {envs[0].state_dim}/{envs[0].action_dim} do not "
                              f"match the checkpoint's {cfg.state_dim}/{cfg.action_dim}")
    return envs


def _start_episode(loop: _Loop, env: Any, seed: int) -> _Slot:
    """Reset ``env`` to ``seed``: the first observation fills the history; an episode solved at reset is done."""
    obs = env.reset(seed)
    cov = None if loop.env_name != "pusht" else float(env.privileged()["coverage"][0])
    slot = _Slot(env, EpisodeRecord(seed=seed, success=bool(env.success), steps=0, max_coverage=cov,
                                    final_coverage=cov))
    for k in loop.keys:
        slot.history[k] = [obs[k]] * loop.policy.config.n_obs_steps
    if loop.videos is not None:
        slot.frames.append(env.render(loop.video_size))
    slot.done = bool(env.success)
    return slot


def _control_step(loop: _Loop, slots: list[_Slot]) -> bool:
    """One batched policy call for the running episodes, then each runs its chunk; False when none is running."""
    active = [s for s in slots if not s.done]
    if not active:
        return False
    batch = _history_batch(active, loop.keys)
    obs_in: Any = batch if loop.policy.config.obs_type == "image" else batch["state"]
    t0 = time.perf_counter()
    actions, nfe = loop.policy.act(obs_in, loop.triple, loop.generator)
    wall = time.perf_counter() - t0
    loop.calls.append({"batch": len(active), "nfe": nfe, "wall_s": wall})
    for slot, chunk in zip(active, actions, strict=True):
        rec = slot.record
        rec.calls += 1
        rec.nfe += nfe
        rec.policy_wall_s += wall / len(active)
        _run_chunk(loop, slot, chunk)
    return True


def _run_chunk(loop: _Loop, slot: _Slot, chunk: np.ndarray) -> None:
    """Execute the chunk's actions until it ends or the episode does; coverage and frames as they come."""
    rec = slot.record
    for a in chunk:
        obs, _, done, info = slot.env.step(a)
        rec.steps += 1
        for k in loop.keys:
            slot.history[k] = [*slot.history[k][1:], obs[k]]
        if "coverage" in info:
            c = float(info["coverage"])
            rec.final_coverage = c
            rec.max_coverage = c if rec.max_coverage is None else max(rec.max_coverage, c)
        if loop.videos is not None:
            slot.frames.append(slot.env.render(loop.video_size))
        if done:
            rec.success = bool(info.get("success", slot.env.success))
            slot.done = True
            break


def _finish_episode(loop: _Loop, slot: _Slot) -> EpisodeRecord:
    if loop.videos is not None:
        name = f"{loop.env_name}_seed{slot.record.seed}_{'success' if slot.record.success else 'fail'}.mp4"
        write_video(slot.frames, loop.videos / name, loop.fps)
        slot.record.video = name
        slot.frames.clear()
    return slot.record


def _summary(loop: _Loop, records: list[EpisodeRecord], cfg: Any, *, seed: int, episodes: int, n_envs: int,
             sample_seed: int, wall_s: float) -> dict[str, Any]:
    calls = loop.calls
    n_success = sum(r.success for r in records)
    lo, hi = wilson_interval(n_success, len(records))
    covs = [r.max_coverage for r in records if r.max_coverage is not None]
    call_ms = [c["wall_s"] * 1000 for c in calls]
    call_nfe = [float(c["nfe"]) for c in calls]
    ep_nfe = [float(r.nfe) for r in records]
    ep_wall = [r.policy_wall_s for r in records]
    return {
        "env": loop.env_name,
        "triple": str(loop.triple),
        "triple_nfe": loop.triple.nfe,
        "action_steps": cfg.n_action_steps,
        "episodes": len(records),
        "seeds": [seed, seed + episodes - 1],
        "vector": n_envs,
        "sample_seed": sample_seed,
        "torch_threads": torch.get_num_threads(),
        "success_rate": n_success / len(records),
        "n_success": n_success,
        "success_ci95": [lo, hi],
        "mean_max_coverage": float(np.mean(covs)) if covs else None,
        "mean_steps": float(np.mean([r.steps for r in records])),
        "per_call": {
            "calls": len(calls),
            "nfe_median": _percentile(call_nfe, 50), "nfe_p95": _percentile(call_nfe, 95),
            "wall_ms_median": _percentile(call_ms, 50), "wall_ms_p95": _percentile(call_ms, 95),
            "batch_median": _percentile([float(c["batch"]) for c in calls], 50),
        },
        "per_episode_totals": {
            "nfe_median": _percentile(ep_nfe, 50), "nfe_p95": _percentile(ep_nfe, 95),
            "policy_wall_s_median": _percentile(ep_wall, 50), "policy_wall_s_p95": _percentile(ep_wall, 95),
        },
        "wall_s": wall_s,
        "per_episode": [vars(r) for r in records],
        "video_dir": str(loop.videos) if loop.videos is not None else None,
    }
