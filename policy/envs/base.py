"""The Task protocol every simulated task follows, its error, and the packing of privileged state.

A task's privileged state is a dict of named float arrays (the layout below, one per task). `sim_state()`
packs it into one float64 vector, which the recorder stores per step (`data/sim_state`); `unpack_privileged`
turns a stored vector back into the dict, so the oracle can label stored episodes without a simulator.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np


class TaskError(ValueError):
    """Bad use of a simulated task (unknown name, bad action, bad argument): one line that names the problem."""


@runtime_checkable
class Task(Protocol):
    """A simulated task with low-dim observation, an upright RGB render and privileged simulator state."""

    name: str
    max_steps: int
    action_dim: int
    state_dim: int
    image_size: int | None
    fps: int
    action_low: np.ndarray
    action_high: np.ndarray

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]: ...

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, dict[str, Any]]: ...

    def render(self, size: int) -> np.ndarray: ...

    def privileged(self) -> dict[str, np.ndarray]: ...

    def sim_state(self) -> np.ndarray: ...

    def restore(self, sim_state: np.ndarray) -> dict[str, np.ndarray]: ...

    @property
    def success(self) -> bool: ...

    @property
    def t(self) -> int: ...

    def close(self) -> None: ...


# task name -> ordered (field, size); the order is the order inside sim_state vectors
PRIVILEGED_LAYOUT: dict[str, list[tuple[str, int]]] = {}


def register_layout(task_name: str, layout: Sequence[tuple[str, int]]) -> None:
    PRIVILEGED_LAYOUT[task_name] = list(layout)


def layout_size(task_name: str) -> int:
    return sum(n for _, n in _layout(task_name))


def _layout(task_name: str) -> list[tuple[str, int]]:
    try:
        return PRIVILEGED_LAYOUT[task_name]
    except KeyError:
        raise TaskError(
            f"unknown task {task_name!r} (known: {', '.join(sorted(PRIVILEGED_LAYOUT))})"
        ) from None


def pack_privileged(task_name: str, priv: Mapping[str, Any]) -> np.ndarray:
    parts = []
    for key, n in _layout(task_name):
        value = np.asarray(priv[key], dtype=np.float64).reshape(-1)
        if value.size != n:
            raise TaskError(f"privileged field {key!r} of {task_name}: expected {n} values, got {value.size}")
        parts.append(value)
    return np.concatenate(parts)


def unpack_privileged(task_name: str, sim_state: Any) -> dict[str, np.ndarray]:
    vec = np.asarray(sim_state, dtype=np.float64).reshape(-1)
    need = layout_size(task_name)
    if vec.size != need:
        raise TaskError(f"sim_state of {task_name}: expected {need} values, got {vec.size}")
    out: dict[str, np.ndarray] = {}
    i = 0
    for key, n in _layout(task_name):
        out[key] = vec[i : i + n].copy()
        i += n
    return out


def check_action(task_name: str, action: Any, dim: int) -> np.ndarray:
    try:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise TaskError(f"{task_name}: action must be {dim} numbers, got {action!r}") from None
    if a.size != dim:
        raise TaskError(f"{task_name}: action must have {dim} values, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise TaskError(f"{task_name}: action has a NaN or infinite value: {a.tolist()}")
    return a


def check_size(size: Any, what: str = "size") -> int:
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not 8 <= int(size) <= 1024:
        raise TaskError(f"{what} must be an integer from 8 to 1024, got {size!r}")
    return int(size)
