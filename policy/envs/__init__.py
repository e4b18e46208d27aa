"""Simulated tasks behind one small protocol (see policy/envs/base.py and docs/envs.md).

```python
from policy.envs import make_env, make_vector_env, TASKS
env = make_env("pusht", image_size=96)
obs = env.reset(0); obs, reward, done, info = env.step(env.action_high / 2)
```
"""

from __future__ import annotations

from typing import Any

# robosuite_tasks sets MUJOCO_GL before anything here can import mujoco; both modules register their
# privileged layouts (neither imports its simulator until a task is built)
from policy.envs import pusht as _pusht  # noqa: F401
from policy.envs import robosuite_tasks as _robosuite_tasks  # noqa: F401
from policy.envs.base import (
    PRIVILEGED_LAYOUT,
    Task,
    TaskError,
    layout_size,
    pack_privileged,
    unpack_privileged,
)
from policy.vocab import TASKS


def make_env(name: str, image_size: int | None = None, **kw: Any) -> Task:
    """A fresh task. `image_size`: add obs["image"] (upright RGB, image_size x image_size) to every observation.

    Keyword arguments go to the task: `max_steps` for all; `render_backend` ("fast" | "pygame") for pusht.
    """
    if name == "pusht":
        from policy.envs.pusht import PushTTask

        return PushTTask(image_size=image_size, **kw)
    if name in ("lift", "can"):
        from policy.envs.robosuite_tasks import RobosuiteTask

        return RobosuiteTask(name, image_size=image_size, **kw)
    raise TaskError(f"unknown task {name!r} (known: {', '.join(TASKS)})")


def make_vector_env(
    name: str, n: int, image_size: int | None = None, asynchronous: bool = False, **kw: Any
) -> Any:
    from policy.envs.vector import make_vector_env as _make

    return _make(name, n, image_size=image_size, asynchronous=asynchronous, **kw)


__all__ = [
    "PRIVILEGED_LAYOUT",
    "TASKS",
    "Task",
    "TaskError",
    "layout_size",
    "make_env",
    "make_vector_env",
    "pack_privileged",
    "unpack_privileged",
]
