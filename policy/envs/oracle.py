"""Oracle phase labels from privileged simulator state: one of I N G S C E per step, then smoothed.

Push-T (distances are between the disk's rim and the T, in gym-pusht pixels of the 512 x 512 world):
  E  coverage > 0.95 (success)
  C  touching the T: gap <= 1 px (pushing in contact)
  N  gap <= 40 px (PUSHT_NEAR_PX: a little more than the disk's diameter)
  I  otherwise
Lift and can (distances between robosuite's grip site and the object's centre):
  E  success (robosuite's _check_success)
  G  grasping: both finger pads touch the object, or the gripper closes within 3 cm of it
  N  within 10 cm (LIFT_NEAR_M)
  I  otherwise
S (stochastic attempts) is never produced by these tasks; it stays in the alphabet for tasks that need it.

`smooth(letters, min_len)` then removes segments shorter than `min_len` steps (contact flicker, a gripper
brushing the object): the shortest short segment is merged into its neighbours, repeatedly. A segment between
two equal neighbours takes their letter; otherwise it joins the longer neighbour (the earlier one on a tie).
Deterministic; the natural order I -> N -> G/S/C -> E is kept wherever the physics kept it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from policy.envs.base import TaskError, unpack_privileged

PHASE_LETTERS = "INGSCE"
PUSHT_NEAR_PX = 40.0
PUSHT_CONTACT_PX = 1.0
PUSHT_SUCCESS = 0.95
LIFT_NEAR_M = 0.10
LIFT_CLOSING_M = 0.03
MIN_SEGMENT = 4


def _as_privileged(task_name: str, privileged: Mapping[str, Any] | np.ndarray) -> Mapping[str, Any]:
    if isinstance(privileged, Mapping):
        return privileged
    return unpack_privileged(task_name, privileged)


def phase(task_name: str, privileged: Mapping[str, Any] | np.ndarray) -> str:
    """The raw (unsmoothed) phase letter of one step, from `env.privileged()` or a stored sim_state vector."""
    p = _as_privileged(task_name, privileged)
    if task_name == "pusht":
        if float(np.asarray(p["coverage"]).reshape(-1)[0]) > PUSHT_SUCCESS:
            return "E"
        gap = float(np.asarray(p["gap"]).reshape(-1)[0])
        if gap <= PUSHT_CONTACT_PX:
            return "C"
        return "N" if gap <= PUSHT_NEAR_PX else "I"
    if task_name in ("lift", "can"):
        if float(np.asarray(p["success"]).reshape(-1)[0]) > 0.5:
            return "E"
        dist = float(np.linalg.norm(np.asarray(p["eef_pos"]) - np.asarray(p["obj_pos"])))
        grasp = float(np.asarray(p["grasp"]).reshape(-1)[0]) > 0.5
        closing = float(np.asarray(p["gripper_cmd"]).reshape(-1)[0]) > 0 and dist < LIFT_CLOSING_M
        if grasp or closing:
            return "G"
        return "N" if dist <= LIFT_NEAR_M else "I"
    raise TaskError(f"oracle: unknown task {task_name!r} (known: pusht, lift, can)")


def _runs(letters: Sequence[str]) -> list[list[Any]]:
    runs: list[list[Any]] = []
    for ch in letters:
        if runs and runs[-1][0] == ch:
            runs[-1][1] += 1
        else:
            runs.append([ch, 1])
    return runs


def smooth(letters: Iterable[str], min_len: int = MIN_SEGMENT) -> str:
    """Merge every segment shorter than `min_len` into its neighbours (see the module docstring)."""
    seq = "".join(letters)
    if isinstance(min_len, bool) or not isinstance(min_len, int) or min_len < 1:
        raise TaskError(f"oracle.smooth: min_len must be a positive integer, got {min_len!r}")
    bad = set(seq) - set(PHASE_LETTERS)
    if bad:
        raise TaskError(
            f"oracle.smooth: letters must be from {PHASE_LETTERS!r}, got {''.join(sorted(bad))!r}"
        )
    runs = _runs(seq)
    while len(runs) > 1:
        short = [i for i, (_, n) in enumerate(runs) if n < min_len]
        if not short:
            break
        i = min(short, key=lambda k: (runs[k][1], k))
        left = runs[i - 1] if i > 0 else None
        right = runs[i + 1] if i + 1 < len(runs) else None
        if left is not None and right is not None and left[0] == right[0]:
            left[1] += runs[i][1] + right[1]
            del runs[i : i + 2]
            continue
        if right is None or (left is not None and left[1] >= right[1]):
            assert left is not None
            left[1] += runs[i][1]
        else:
            right[1] += runs[i][1]
        del runs[i]
    return "".join(ch * n for ch, n in runs)


def label(
    task_name: str, privileged_seq: Iterable[Mapping[str, Any] | np.ndarray], min_len: int = MIN_SEGMENT
) -> str:
    """Smoothed phase letters of a whole episode (one privileged dict or sim_state vector per step)."""
    return smooth((phase(task_name, p) for p in privileged_seq), min_len)


def to_indices(letters: str, alphabet: str = PHASE_LETTERS) -> np.ndarray:
    """Letters as uint8 indices into `alphabet` (what the recorder stores as data/phase)."""
    lut = {ch: i for i, ch in enumerate(alphabet)}
    try:
        return np.array([lut[ch] for ch in letters], dtype=np.uint8)
    except KeyError as exc:
        raise TaskError(f"oracle: letter {exc.args[0]!r} is not in {alphabet!r}") from None


def segments(letters: str) -> list[tuple[str, int, int]]:
    """(letter, start, stop) of each segment, stop exclusive."""
    out = []
    start = 0
    for ch, n in _runs(letters):
        out.append((ch, start, start + n))
        start += n
    return out
