"""A tiny Push-T dataset for the browser tests: real gym-pusht renders, a scripted push, rule-based phases.

The scripted motion (go behind the block, then push it towards the goal) and the phase rule (far: I, close: N,
touching: C, last steps: E) are only meant to give pages realistic frames and an oracle phase per step for the
simulated annotators; they are not the project's expert or oracle.
"""

from __future__ import annotations

from pathlib import Path

import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
import gymnasium as gym
import numpy as np

from policy.episodes import EpisodeWriter

PHASE_LETTERS = "INGSCE"
GOAL = np.array([256.0, 256.0])


def _episode(seed: int, steps: int, size: int) -> dict[str, np.ndarray]:
    env = gym.make(
        "gym_pusht/PushT-v0", obs_type="pixels_agent_pos", render_mode="rgb_array",
        observation_width=size, observation_height=size,
    )
    obs, info = env.reset(seed=seed)
    sim = env.unwrapped
    imgs, states, actions, phases = [], [], [], []
    pushing = False
    for t in range(steps):
        block = np.array(sim.block.position, dtype=float)
        agent = np.array(sim.agent.position, dtype=float)
        away = block - GOAL
        away /= max(np.linalg.norm(away), 1e-6)
        behind = block + 70.0 * away
        pushing = pushing or np.linalg.norm(agent - behind) < 25.0
        target = block - 40.0 * away if pushing else behind
        action = agent + np.clip(target - agent, -40.0, 40.0)
        if t >= steps - max(2, steps // 8):
            letter = "E"
        elif info.get("n_contacts", 0) > 0:
            letter = "C"
        elif np.linalg.norm(agent - block) < 110.0:
            letter = "N"
        else:
            letter = "I"
        imgs.append(obs["pixels"])
        states.append(np.array([*agent, *block, sim.block.angle], dtype=np.float32))
        actions.append(action.astype(np.float32))
        phases.append(PHASE_LETTERS.index(letter))
        obs, _reward, _term, _trunc, info = env.step(action)
    env.close()
    return {
        "img": np.stack(imgs).astype(np.uint8),
        "state": np.stack(states),
        "action": np.stack(actions),
        "reward": np.zeros(steps, np.float32),
        "success": np.zeros(steps, bool),
        "phase": np.array(phases, np.uint8),
    }


def build_pusht_store(out: Path, *, episodes: int = 3, steps: int = 60, size: int = 96, seed: int = 7) -> Path:
    """Write `episodes` scripted Push-T episodes as a native episode store at `out`."""
    attrs = {"env": "pusht", "fps": 10, "image_size": size, "phase_letters": PHASE_LETTERS, "source": "browser tests"}
    with EpisodeWriter(out, attrs=attrs) as writer:
        for i in range(episodes):
            writer.add_episode(_episode(seed + i, steps, size), info={"env": "pusht", "seed": seed + i, "expert": "scripted-test"})
    return out
