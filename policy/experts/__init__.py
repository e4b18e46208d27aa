"""Scripted experts that act from privileged simulator state (so they can take over from any state).

```python
from policy.experts import make_expert
expert = make_expert("pusht", seed=0)
expert.reset(seed)            # new episode: redraws the expert's randomness
action = expert.act(env)      # reads env.privileged()
```
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from policy.envs.base import TaskError
from policy.vocab import TASKS

EXPERTS: tuple[str, ...] = TASKS  # every task has a scripted expert


@runtime_checkable
class Expert(Protocol):
    name: str

    def reset(self, seed: int | None = None) -> None: ...

    def act(self, env: Any) -> Any: ...


def make_expert(name: str, seed: int = 0) -> Expert:
    """The scripted expert for task `name` ("pusht", "lift" or "can")."""
    if name == "pusht":
        from policy.experts.pusht_expert import PushTExpert

        return PushTExpert(seed)
    if name in ("lift", "can"):
        from policy.experts.robosuite_expert import RobosuiteExpert

        return RobosuiteExpert(name, seed)
    raise TaskError(f"no scripted expert for task {name!r} (known: {', '.join(EXPERTS)})")


__all__ = ["EXPERTS", "Expert", "make_expert"]
