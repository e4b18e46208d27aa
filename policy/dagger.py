"""DAgger for SIP policies: roll out the current policy, relabel the visited states with the scripted expert,
append them as new episodes, train further.

The scripted experts act from privileged simulator state (`expert.act(env)`), so they can label any state
the policy reaches, including the off-distribution ones a policy trained on clean demos never saw
(recovery data). Each rollout executes the policy's action chunks (or, with probability `beta` per chunk,
the expert's own actions, which keeps early rounds near the demonstrations); every visited step is stored
with the observation the policy saw and the action the expert would have taken there.

Rollout seeds must be disjoint from the evaluation seeds (100000..): the default starts at 200000.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policy.triple import Triple

Progress = Callable[[float, str], None]


class DaggerError(ValueError):
    """Bad DAgger arguments."""


@dataclass
class DaggerRound:
    round: int
    data: Path
    episodes: int
    steps: int
    rollout_success: float
    checkpoint: Path


def collect(
    policy: Any,
    env_name: str,
    out: str | Path,
    *,
    episodes: int = 50,
    seed: int = 200000,
    triple: str | Triple = "10:euler:ode",
    vector: int = 8,
    beta: float = 0.0,
    sample_seed: int = 0,
    expert_name: str | None = None,
    max_steps: int | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Roll out `policy`, label every visited state with the expert, write the episodes to a new store `out`."""
    from policy.envs import make_env
    from policy.episodes import EpisodeWriter
    from policy.experts import make_expert

    if episodes < 1 or vector < 1:
        raise DaggerError("episodes and vector must be >= 1")
    if not 0.0 <= beta <= 1.0:
        raise DaggerError(f"beta must lie in [0, 1], got {beta}")
    triple = Triple.parse(triple)
    cfg = policy.config
    if cfg.obs_type != "state":
        raise DaggerError("DAgger collection supports low-dim (state) policies")
    gen = torch.Generator().manual_seed(int(sample_seed))
    mix = np.random.default_rng(int(sample_seed))
    n_envs = min(vector, episodes)
    envs = [make_env(env_name, **({} if max_steps is None else {"max_steps": max_steps})) for _ in range(n_envs)]
    experts = [make_expert(expert_name or env_name, seed) for _ in range(n_envs)]
    successes = total_steps = 0
    with EpisodeWriter(out, attrs={"env": env_name, "fps": int(getattr(envs[0], "fps", 10)),
                                   "source": "dagger", "triple": str(triple), "beta": beta}) as writer:
        for g0 in range(0, episodes, n_envs):
            seeds = list(range(seed + g0, seed + min(g0 + n_envs, episodes)))
            live = [_start(env, expert, s, cfg.n_obs_steps)
                    for env, expert, s in zip(envs, experts, seeds, strict=False)]
            while _control_step(live, policy, triple, gen, mix, beta):
                pass
            for e in live:
                if not e["states"]:
                    continue  # solved at reset: nothing visited
                successes += _write(writer, e, expert_name or env_name)
                total_steps += len(e["states"])
            if progress is not None:
                progress(min(g0 + n_envs, episodes) / episodes, f"DAgger rollouts {min(g0 + n_envs, episodes)}/{episodes}")
    for env in envs:
        env.close()
    return {"out": str(out), "episodes": episodes, "steps": total_steps, "rollout_success": successes / episodes}


def _start(env: Any, expert: Any, seed: int, n_obs_steps: int) -> dict[str, Any]:
    """A rollout slot reset to ``seed``: its observation history and the visited states with expert labels."""
    obs = env.reset(seed)
    expert.reset(seed)
    return {"env": env, "expert": expert, "seed": seed, "hist": [obs["state"]] * n_obs_steps,
            "states": [], "labels": [], "success": [], "done": bool(env.success)}


def _control_step(live: list[dict[str, Any]], policy: Any, triple: Triple, gen: torch.Generator,
                  mix: np.random.Generator, beta: float) -> bool:
    """One batched policy call for the running slots; each runs its chunk (or, with probability beta, the
    expert's actions), recording every visited state with the expert's action. False when none is running."""
    active = [e for e in live if not e["done"]]
    if not active:
        return False
    batch = np.stack([np.stack(e["hist"]) for e in active])
    actions, _ = policy.act(batch, triple, gen)
    for e, chunk in zip(active, actions, strict=True):
        use_expert = mix.random() < beta
        for a in chunk:
            env = e["env"]
            label = np.asarray(e["expert"].act(env), dtype=np.float32)
            e["states"].append(e["hist"][-1])
            e["labels"].append(label)
            obs, _, done, info = env.step(label if use_expert else a)
            e["success"].append(bool(info.get("success", False)))
            e["hist"] = [*e["hist"][1:], obs["state"]]
            if done:
                e["done"] = True
                break
    return True


def _write(writer: Any, e: dict[str, Any], expert: str) -> bool:
    """Append the slot's relabelled episode; returns whether the rollout succeeded."""
    ok = bool(e["success"][-1])
    writer.add_episode(
        {"state": np.stack(e["states"]).astype(np.float32), "action": np.stack(e["labels"]),
         "success": np.asarray(e["success"], dtype=bool)},
        info={"seed": e["seed"], "expert": f"dagger-relabel:{expert}", "success": ok},
    )
    return ok


def dagger(
    checkpoint: str | Path,
    data: Sequence[str | Path],
    env_name: str,
    work_dir: str | Path,
    *,
    rounds: int = 2,
    episodes_per_round: int = 50,
    epochs_per_round: int = 50,
    seed: int = 200000,
    triple: str | Triple = "10:euler:ode",
    beta: float = 0.0,
    vector: int = 16,
    lr: float = 1e-4,
    progress: Progress | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> list[DaggerRound]:
    """Alternate collection and training; round r's checkpoint is work_dir/round_r/ckpt, data work_dir/round_r/data.

    Training of each round starts from the previous checkpoint's weights (`train(init_from=...)`) on the
    original data plus every DAgger store so far, with a fresh warm-up and cosine schedule peaking at `lr`.
    """
    from policy.modeling_sip import SIPPolicy
    from policy.train import TrainConfig, load_train_state, train

    if not lr > 0:  # checked before the rollouts, not after minutes of them
        raise DaggerError(f"lr must be > 0 (got {lr})")
    work = Path(work_dir)
    all_data = [Path(d) for d in data]
    current = Path(checkpoint)
    saved = load_train_state(current)
    base = TrainConfig.parse(saved["train_config"]) if saved else None
    out: list[DaggerRound] = []
    for r in range(1, rounds + 1):
        rdir = work / f"round_{r}"
        policy = SIPPolicy.from_pretrained(current)
        info = collect(policy, env_name, rdir / "data", episodes=episodes_per_round,
                       seed=seed + (r - 1) * episodes_per_round, triple=triple, vector=vector, beta=beta,
                       sample_seed=r, progress=progress)
        all_data.append(rdir / "data")
        cfg = TrainConfig(interpolant=policy.config.interpolant, target=policy.config.target,
                          obs_type=policy.config.obs_type, epochs=epochs_per_round, lr=lr,
                          seed=(base.seed if base else 0) + r,
                          checkpoint_every=max(1, epochs_per_round // 2))
        train(all_data, rdir / "ckpt", cfg, init_from=current, progress=progress, should_stop=should_stop)
        current = rdir / "ckpt"
        out.append(DaggerRound(r, rdir / "data", info["episodes"], info["steps"], info["rollout_success"], current))
    return out
