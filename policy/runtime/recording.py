"""Record a policy's own closed-loop episodes into the episode store, with the simulator state of every step.

    record_rollouts(policy, "pusht", "datasets/v2-rollouts", episodes=20, seed=400000, triple="5:euler:ode:euler")

The store has the layout of `dasip demo record` (policy/record.py): per step the frame (`img`, rendered the
way the runtime renders the classifier's frame), the low-dim observation `state`, the `action` executed, the
`reward`, `success`, the smoothed oracle `phase` and the privileged `sim_state` (so `env.restore` puts a
simulator back at any step: policy/runtime/difficulty.py does). Per episode: env, seed, expert
("policy:<triple>"), length, success, inference_seed. Why the policy's own episodes and not the expert's:
the states where a cheap triple fails are the ones the policy visits, including those no expert reaches.

Each env seed runs with the generator `episode_generator(inference_seed, env_seed)`, as in a rollout run, so
an episode recorded here is the fixed-triple rollout of the same seeds (up to float rounding of batches).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from policy.runtime.errors import RuntimeConfigError
from policy.runtime.grouping import episode_generator, sample_group
from policy.triple import Triple, TripleError


@dataclass
class _Episode:
    env: Any
    seed: int
    generator: Any
    history: list[np.ndarray]
    steps: dict[str, list[Any]]
    letters: list[str]
    done: bool = False
    success: bool = False


def _observe(ep: _Episode, obs: dict[str, np.ndarray], frame_size: int | None) -> None:
    """Append what the state the next action is taken in looks like (frame, observation, privileged state)."""
    from policy.envs import oracle

    env = ep.env
    if frame_size is not None:
        ep.steps["img"].append(env.render(frame_size))
    ep.steps["state"].append(np.asarray(obs["state"], np.float32))
    ep.steps["sim_state"].append(env.sim_state())
    ep.steps["success"].append(bool(env.success))
    ep.letters.append(oracle.phase(env.name, env.privileged()))


def record_rollouts(policy: Any, task: str, out: str | Path, *, episodes: int = 20, seed: int = 400000,
                    triple: str = "5:euler:ode:euler", inference_seed: int = 0, vector: int = 20,
                    frame_size: int | None = 96, max_steps: int | None = None) -> dict[str, Any]:
    """Roll out `policy` (loaded) at `triple` on env seeds seed.. and write the episodes to a new store `out`."""
    from policy.envs import PRIVILEGED_LAYOUT, TaskError, make_env, oracle
    from policy.episodes import EpisodeWriter

    try:
        t = Triple.parse(triple)
    except TripleError as exc:
        raise RuntimeConfigError(f"triple: {exc}") from None
    if episodes < 1 or vector < 1:
        raise RuntimeConfigError("episodes and vector must be at least 1")
    if Path(out).exists():
        raise RuntimeConfigError(f"out: {out} already exists (choose a new folder)")
    cfg = policy.config
    try:
        envs = [make_env(task, **({} if max_steps is None else {"max_steps": max_steps}))
                for _ in range(min(vector, episodes))]
    except TaskError as exc:
        raise RuntimeConfigError(f"env: {exc}") from None
    attrs = {"env": task, "fps": envs[0].fps, "source": "dasip difficulty record", "triple": str(t),
             "inference_seed": inference_seed, "seed": seed, "max_steps": envs[0].max_steps,
             "sim_state_layout": [[k, n] for k, n in PRIVILEGED_LAYOUT[task]], "phase_letters": oracle.PHASE_LETTERS}
    if frame_size is not None:
        attrs["image_size"] = frame_size
    successes = steps = 0
    try:
        with EpisodeWriter(out, attrs=attrs) as writer:
            for first in range(seed, seed + episodes, len(envs)):
                seeds = list(range(first, min(first + len(envs), seed + episodes)))
                batch = [_start(env, s, inference_seed, cfg.n_obs_steps, frame_size) for env, s in zip(envs, seeds,
                                                                                                    strict=False)]
                while _control_step(policy, batch, t, frame_size):
                    pass
                for ep in batch:
                    writer.add_episode(_arrays(ep), info={"seed": ep.seed, "expert": f"policy:{t}",
                                                          "success": ep.success, "inference_seed": inference_seed})
                    successes += int(ep.success)
                    steps += len(ep.steps["state"])
    finally:
        for env in envs:
            env.close()
    return {"out": str(out), "episodes": episodes, "steps": steps, "successes": successes}


def _start(env: Any, seed: int, inference_seed: int, n_obs: int, frame_size: int | None) -> _Episode:
    obs = env.reset(seed)
    ep = _Episode(env, seed, episode_generator(inference_seed, seed), [obs["state"]] * n_obs,
                  {k: [] for k in ("img", "state", "sim_state", "success", "action", "reward")}, [])
    _observe(ep, obs, frame_size)
    ep.done = ep.success = bool(env.success)
    return ep


def _control_step(policy: Any, batch: list[_Episode], triple: Triple, frame_size: int | None) -> bool:
    live = [ep for ep in batch if not ep.done]
    if not live:
        return False
    result = sample_group(policy, np.stack([np.stack(ep.history) for ep in live]), triple,
                          [ep.generator for ep in live])
    for ep, chunk in zip(live, result.actions, strict=True):
        for a in chunk:
            obs, reward, done, info = ep.env.step(a)
            ep.steps["action"].append(np.asarray(a, np.float32))
            ep.steps["reward"].append(float(reward))
            ep.history = [*ep.history[1:], obs["state"]]
            if done:
                ep.done, ep.success = True, bool(info.get("success", ep.env.success))
                break
            _observe(ep, obs, frame_size)
    return True


def _arrays(ep: _Episode) -> dict[str, np.ndarray]:
    """Per-step arrays; a step is a state and the action taken in it (the final state, with no action, is
    not stored: the store's arrays all have one row per action)."""
    from policy.envs import oracle

    n = len(ep.steps["action"])
    if n == 0:  # solved at reset: keep the one state with a no-op action (the store needs one step)
        ep.steps["action"].append(np.asarray(ep.steps["state"][0][-2:], np.float32))
        ep.steps["reward"].append(1.0)
        n = 1
    data = {k: np.asarray(v[:n]) for k, v in ep.steps.items() if v}
    data["phase"] = oracle.to_indices(oracle.smooth(ep.letters[:n]))
    return data
