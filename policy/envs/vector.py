"""Tasks as gymnasium environments, and several of them stepped at once with gymnasium's vector API."""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from policy.envs.base import Task, TaskError


class TaskEnv(gym.Env):
    """A Task as a gymnasium.Env: terminated = success, truncated = the task's step limit.

    `render()` returns the upright frame at `render_size` (the observation image when `image_size` is set).
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, name: str, image_size: int | None = None, render_size: int = 96, **kw: Any) -> None:
        from policy.envs import make_env

        self.task: Task = make_env(name, image_size=image_size, **kw)
        self.render_mode = "rgb_array"
        self.render_size = int(image_size or render_size)
        self.metadata = {**self.metadata, "render_fps": self.task.fps}
        obs_spaces: dict[str, spaces.Space] = {
            "state": spaces.Box(-np.inf, np.inf, (self.task.state_dim,), np.float32)
        }
        if image_size is not None:
            obs_spaces["image"] = spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(
            self.task.action_low, self.task.action_high, (self.task.action_dim,), np.float32
        )

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        obs = self.task.reset(seed)
        return obs, {"success": False}

    def step(self, action: Any) -> tuple[dict, float, bool, bool, dict]:
        obs, reward, done, info = self.task.step(action)
        terminated = bool(info["success"])
        return obs, reward, terminated, bool(done and not terminated), info

    def render(self) -> np.ndarray:
        return self.task.render(self.render_size)

    def close(self) -> None:
        self.task.close()


def make_vector_env(
    name: str, n: int, image_size: int | None = None, asynchronous: bool = False, **kw: Any
) -> gym.vector.VectorEnv:
    """`n` copies of a task behind gymnasium's SyncVectorEnv (or AsyncVectorEnv: one process each).

    `reset(seed=s)` seeds copy i with s + i (gymnasium's rule); episodes that end are reset on the next step
    (gymnasium's default autoreset), with a fresh random seed.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise TaskError(f"make_vector_env: n must be a positive integer, got {n!r}")
    fns = [functools.partial(TaskEnv, name, image_size, **kw) for _ in range(n)]
    if asynchronous:
        return gym.vector.AsyncVectorEnv(fns, context="spawn")
    return gym.vector.SyncVectorEnv(fns)
