"""Oracle phase labels from privileged simulator state: one of I N G S C E per step, then smoothed.

The phases are meant to be what a careful person labels from the frame alone (docs/envs.md, "Oracle phases"):
every threshold is a distance one can see in a 96 px frame, and the smoothing only removes what a single
frame cannot show (a disk leaving the T for a moment between two pushes, a one-step flicker).

Push-T (distances are between the disk's rim and the T, in gym-pusht pixels of the 512 x 512 world; one pixel
of a 96 px frame is 5.3 of them):
  E  coverage > 0.95 (success)
  C  touching the T: gap <= 5 px (PUSHT_CONTACT_PX: under one pixel of a 96 px frame, where the disk and the
     T's 4 px outline meet; gym-pusht's own contact test is a 1 px gap nobody can see)
  N  gap <= 40 px (PUSHT_NEAR_PX: a little more than the disk's diameter)
  I  otherwise
Lift and can (distances between robosuite's grip site and the object's centre):
  E  success (robosuite's _check_success)
  G  grasping: the grip site within 2 cm of the object's centre (LIFT_AT_M: the object between the
     fingers, which a frame shows; the close command alone does not show yet), both finger pads touch
     the object, or the gripper closes within 3 cm of it (LIFT_CLOSING_M)
  N  within 10 cm (LIFT_NEAR_M)
  I  otherwise
S (stochastic attempts) is never produced by these tasks; it stays in the alphabet for tasks that need it.

`smooth(letters, min_len, bridge)` then works on the letters of a whole episode:
- bridging (hysteresis): a run of I or N shorter than `bridge` steps between two runs of the same interaction
  letter (G, S or C), each at least `min_len` long, takes that letter: the disk walking a few steps around the
  T to its next push is still pushing, the gripper opening for a moment is still grabbing;
- merging: segments shorter than `min_len` steps (contact flicker, a gripper brushing the object) are removed:
  the shortest short segment is merged into its neighbours, repeatedly. A segment between two equal neighbours
  takes their letter; otherwise it joins the longer neighbour (the earlier one on a tie).
Both repeat until nothing changes. Deterministic and idempotent; the natural order I -> N -> G/S/C -> E is kept
wherever the physics kept it. `PhaseTracker` is the causal form for a running episode (no look-ahead).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from policy.envs.base import TaskError, unpack_privileged

PHASE_LETTERS = "INGSCE"
INTERACTION = "GSC"  # letters a short I/N run between two equal ones is bridged into
PUSHT_NEAR_PX = 40.0
PUSHT_CONTACT_PX = 5.0
PUSHT_SUCCESS = 0.95
LIFT_NEAR_M = 0.10
LIFT_CLOSING_M = 0.03
LIFT_AT_M = 0.02
MIN_SEGMENT = 4
BRIDGE = 10  # steps: 1 s of Push-T (10 Hz), 0.5 s of Lift (20 Hz)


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
        # the object between the fingers is what a frame shows; the close command itself shows nothing yet
        if grasp or closing or dist < LIFT_AT_M:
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


def _check_int(value: Any, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise TaskError(f"oracle.smooth: {name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _bridge(runs: list[list[Any]], bridge: int, min_len: int) -> bool:
    """Give each short I/N run between two equal interaction runs (each at least min_len long, so a
    one-step touch is flicker, not a push) their letter; True if any changed."""
    changed = False
    i = 1
    while i + 1 < len(runs):
        left, mid, right = runs[i - 1], runs[i], runs[i + 1]
        if (mid[0] in "IN" and mid[1] < bridge and left[0] == right[0] and left[0] in INTERACTION
                and min(left[1], right[1]) >= min_len):
            left[1] += mid[1] + right[1]
            del runs[i : i + 2]
            changed = True
        else:
            i += 1
    return changed


def _merge_shortest(runs: list[list[Any]], min_len: int) -> bool:
    """Merge the shortest segment under min_len into its neighbours; True if one was merged."""
    short = [i for i, (_, n) in enumerate(runs) if n < min_len]
    if len(runs) < 2 or not short:
        return False
    i = min(short, key=lambda k: (runs[k][1], k))
    left = runs[i - 1] if i > 0 else None
    right = runs[i + 1] if i + 1 < len(runs) else None
    if left is not None and right is not None and left[0] == right[0]:
        left[1] += runs[i][1] + right[1]
        del runs[i : i + 2]
        return True
    if right is None or (left is not None and left[1] >= right[1]):
        assert left is not None
        left[1] += runs[i][1]
    else:
        right[1] += runs[i][1]
    del runs[i]
    return True


def smooth(letters: Iterable[str], min_len: int = MIN_SEGMENT, bridge: int = BRIDGE) -> str:
    """Bridge short I/N runs inside an interaction and merge every segment shorter than `min_len` into its
    neighbours (see the module docstring). `bridge=0` turns bridging off."""
    seq = "".join(letters)
    min_len = _check_int(min_len, "min_len", 1)
    bridge = _check_int(bridge, "bridge", 0)
    bad = set(seq) - set(PHASE_LETTERS)
    if bad:
        raise TaskError(
            f"oracle.smooth: letters must be from {PHASE_LETTERS!r}, got {''.join(sorted(bad))!r}"
        )
    runs = _runs(seq)
    # bridging first, so a short pause between two pushes is not merged into the wrong side
    while _bridge(runs, bridge, min_len) or _merge_shortest(runs, min_len):
        pass
    return "".join(ch * n for ch, n in runs)


def label(
    task_name: str,
    privileged_seq: Iterable[Mapping[str, Any] | np.ndarray],
    min_len: int = MIN_SEGMENT,
    bridge: int = BRIDGE,
) -> str:
    """Smoothed phase letters of a whole episode (one privileged dict or sim_state vector per step)."""
    return smooth((phase(task_name, p) for p in privileged_seq), min_len, bridge)


class PhaseTracker:
    """The oracle for a running episode, causal: `update(privileged)` gives this step's letter.

    `phase()` plus the bridge's hysteresis as far as it can be had without look-ahead: after an interaction
    letter (G, S, C), I or N steps keep that letter for up to `bridge - 1` steps, so a short pause between two
    pushes reads as pushing. (`smooth` also sees where a pause ends; this cannot, so a long pause starts
    `bridge - 1` steps late.) Segments shorter than `min_len` are not removed: that needs the future.
    """

    def __init__(self, task_name: str, bridge: int = BRIDGE) -> None:
        self.task_name = task_name
        self.bridge = _check_int(bridge, "bridge", 0)
        self.reset()

    def reset(self) -> None:
        self._held: str | None = None
        self._paused = 0

    def update(self, privileged: Mapping[str, Any] | np.ndarray) -> str:
        raw = phase(self.task_name, privileged)
        if raw in INTERACTION:
            self._held, self._paused = raw, 0
            return raw
        if raw in "IN" and self._held is not None and self._paused + 1 < self.bridge:
            self._paused += 1
            return self._held
        self._held = None
        return raw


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
