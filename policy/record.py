"""Record scripted-expert episodes into the episode store (`dasip demo record`).

Per step t (the arrays of `data/`):
  img       (H, W, 3) uint8   the upright frame of the state the action is taken in
  state     float32           the task's low-dim observation of that state
  action    float32           the expert's action
  reward    float32           the reward received for that action
  success   bool              whether that state is a success state
  phase     uint8             the smoothed oracle phase of that state, an index into "INGSCE"
  sim_state float64           the privileged vector of that state (`policy.envs.unpack_privileged` reads it;
                              `env.restore(sim_state)` puts a simulator back there: DAgger)
Per episode (`attrs["episodes"]`): env, seed, expert, length, success, success_step (first success state or
null). Episode i uses seed `seed + i` for both the task and the expert.

After the first success state the recorder keeps going for `hold` more steps (the expert backs away or keeps
lifting), so that every successful episode ends with an E segment at least as long as the oracle's minimum.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from policy.envs import PRIVILEGED_LAYOUT, TASKS, TaskError, make_env, oracle
from policy.experts import make_expert


class RecordError(ValueError):
    """Bad arguments to record(): one line naming the argument (or the output folder) and the problem."""


@dataclass(frozen=True)
class RecordSummary:
    """What record() wrote; os.PathLike, so `Path(record(...))` is the dataset folder."""

    out: Path
    episodes: int
    steps: int
    successes: int
    seconds: float

    @property
    def success_rate(self) -> float:
        return self.successes / max(1, self.episodes)

    @property
    def steps_per_second(self) -> float:
        return self.steps / max(1e-9, self.seconds)

    def __fspath__(self) -> str:
        return str(self.out)


def _check_int(value: Any, name: str, low: int, high: int | None = None) -> int:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, np.integer))
        or value < low
        or (high is not None and value > high)
    ):
        span = f"from {low} to {high}" if high is not None else f">= {low}"
        raise RecordError(f"{name} must be an integer {span}, got {value!r}")
    return int(value)


def run_episode(
    env: Any, expert: Any, seed: int, image_size: int | None, hold: int = oracle.MIN_SEGMENT + 1
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """One expert episode on `env` with `seed`; returns (per-step arrays, per-episode info)."""
    expert.reset(seed)
    obs = env.reset(seed)
    imgs, states, actions, rewards, succ, sims, letters = [], [], [], [], [], [], []
    success_step: int | None = None
    t = 0
    while True:
        if image_size is not None:
            imgs.append(env.render(image_size))
        priv = env.privileged()
        states.append(obs["state"])
        sims.append(env.sim_state())
        letters.append(oracle.phase(env.name, priv))
        succ.append(env.success)
        if env.success and success_step is None:
            success_step = t
        action = np.asarray(expert.act(env), dtype=np.float32)
        obs, reward, _, _ = env.step(action)
        actions.append(action)
        rewards.append(reward)
        t += 1
        if success_step is not None and t >= success_step + hold:
            break
        if success_step is None and t >= env.max_steps:
            break
    data: dict[str, np.ndarray] = {
        "state": np.stack(states).astype(np.float32),
        "action": np.stack(actions).astype(np.float32),
        "reward": np.asarray(rewards, np.float32),
        "success": np.asarray(succ, bool),
        "phase": oracle.to_indices(oracle.smooth(letters)),
        "sim_state": np.stack(sims).astype(np.float64),
    }
    if image_size is not None:
        data["img"] = np.stack(imgs)
    info = {
        "seed": int(seed),
        "expert": getattr(expert, "name", type(expert).__name__),
        "length": int(t),
        "success": success_step is not None,
        "success_step": success_step,
    }
    return data, info


def record(
    task_name: str,
    episodes: int,
    out: str | Path,
    seed: int = 0,
    image_size: int | None = 256,
    progress: bool = True,
) -> RecordSummary:
    """Run the scripted expert for `episodes` episodes and write them to a new store at `out` (atomically)."""
    from policy.episodes import EpisodeWriter

    if task_name not in TASKS:
        raise RecordError(f"unknown env {task_name!r} (choose from {', '.join(TASKS)})")
    episodes = _check_int(episodes, "episodes", 1)
    seed = _check_int(seed, "seed", 0, 2**31 - 1)
    if image_size is not None:
        image_size = _check_int(image_size, "image-size", 8, 1024)
    out = Path(out)
    if out.exists():
        raise RecordError(f"{out}: already exists (choose a new folder)")
    try:
        env = make_env(task_name)
    except TaskError as exc:
        raise RecordError(str(exc)) from None
    expert = make_expert(task_name, seed)
    attrs = {
        "env": task_name,
        "fps": env.fps,
        "source": "dasip demo record",
        "expert": getattr(expert, "name", ""),
        "seed": seed,
        "max_steps": env.max_steps,
        "action_dim": env.action_dim,
        "state_dim": env.state_dim,
        "sim_state_layout": [[k, n] for k, n in PRIVILEGED_LAYOUT[task_name]],
        "phase_letters": oracle.PHASE_LETTERS,
        "phase_min_segment": oracle.MIN_SEGMENT,
    }
    if image_size is not None:
        attrs["image_size"] = image_size
    if task_name in ("lift", "can"):
        attrs["gripper"] = {"key": "action", "dim": env.action_dim - 1}  # for the frame extractor
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc=f"record {task_name}", unit="episode")
    start = time.perf_counter()
    steps = successes = 0
    try:
        with EpisodeWriter(out, attrs=attrs) as writer:
            for i in range(episodes):
                data, info = run_episode(env, expert, seed + i, image_size)
                writer.add_episode(data, info=info)
                steps += info["length"]
                successes += int(info["success"])
                if bar is not None:
                    bar.set_postfix(success=f"{successes}/{i + 1}", steps=steps, refresh=False)
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        env.close()
    return RecordSummary(out, episodes, steps, successes, time.perf_counter() - start)
