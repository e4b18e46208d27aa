"""Choose the steps of each episode that become frames for labelling.

Every k-th step (the paper labels every 5th) and the last step, plus, with `adaptive=True`, steps where
something changes that a fixed stride could skip:

- "image-change":  the picture changes much more than usual between two consecutive steps;
- "gripper":       the gripper command (or a gripper state dimension) flips between open and closed;
- "state-change":  state dimensions that are mostly at rest start or stop moving (Push-T: the T starts or
                   stops moving, i.e. contact begins or ends; Lift: the cube leaves the table);
- "action-change": the commanded action jumps (a new contact, a new push direction).

Only signals a real robot log has are used: images, actions and states. The oracle `phase` is NEVER read (it
is the answer the annotators are asked for). Adaptive picks closer than `min_gap` steps to a pick already taken
are dropped as near-duplicates. The result depends only on the input: no randomness.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from policy.episodes.store import EpisodeStore

# adaptive reasons in the order they win a tie for the same neighbourhood
_PRIORITY = {"gripper": 0, "state-change": 1, "image-change": 2, "action-change": 3}
# ignore image changes below this mean absolute grey-level difference (sensor noise, codec noise)
MIN_IMAGE_CHANGE = 3.0
# a change is unusual when it lies this many robust standard deviations (1.4826 MAD) above the median
OUTLIER_K = 4.0


@dataclass(frozen=True, order=True)
class Pick:
    """One chosen step: episode index, step index inside the episode, why it was chosen."""

    episode: int
    index: int
    reason: str


def _robust_threshold(x: np.ndarray, floor: float) -> float:
    if len(x) == 0:
        return float("inf")
    med = float(np.median(x))
    mad = float(np.median(np.abs(x - med))) * 1.4826
    return max(floor, med + OUTLIER_K * mad)


def _peaks(x: np.ndarray, thr: float) -> list[int]:
    """Positions of local maxima above thr (the first of a flat top)."""
    out = []
    for i, v in enumerate(x):
        if v <= thr:
            continue
        left = x[i - 1] if i > 0 else -np.inf
        right = x[i + 1] if i + 1 < len(x) else -np.inf
        if v > left and v >= right:
            out.append(i)
    return out


def image_changes(images: np.ndarray) -> np.ndarray:
    """Mean absolute grey-level difference between step t-1 and t, for t = 1..T-1 (on a <= 64 px grid)."""
    if len(images) < 2:
        return np.zeros(0)
    stride = max(1, max(images.shape[1:3]) // 64)
    grey = images[:, ::stride, ::stride].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    return np.abs(np.diff(grey, axis=0)).mean(axis=(1, 2))


def _image_picks(images: np.ndarray) -> list[tuple[int, str, float]]:
    d = image_changes(images)
    thr = _robust_threshold(d, MIN_IMAGE_CHANGE)
    return [(int(i) + 1, "image-change", float(d[i] / thr)) for i in _peaks(d, thr)]


def _gripper_picks(signal: np.ndarray) -> list[tuple[int, str, float]]:
    """Steps where a gripper signal crosses the middle of its range (open <-> closed)."""
    lo, hi = float(signal.min()), float(signal.max())
    if hi - lo < 1e-6:
        return []
    closed = signal > (lo + hi) / 2
    flips = np.flatnonzero(closed[1:] != closed[:-1]) + 1
    return [(int(t), "gripper", 1.0) for t in flips]


def _action_picks(action: np.ndarray, skip_dim: int | None) -> list[tuple[int, str, float]]:
    a = action.reshape(len(action), -1).astype(np.float64)
    if skip_dim is not None and a.shape[1] > 1:
        a = np.delete(a, skip_dim % a.shape[1], axis=1)
    if len(a) < 3:
        return []
    scale = a.std(axis=0)
    scale[scale < 1e-9] = 1.0
    jumps = np.linalg.norm(np.diff(a / scale, axis=0), axis=1)
    # a jump must also be large in absolute terms: at least one standard deviation of the action
    thr = _robust_threshold(jumps, 1.0)
    return [(int(i) + 1, "action-change", float(jumps[i] / thr)) for i in _peaks(jumps, thr)]


def _runs_debounced(flags: np.ndarray, min_run: int) -> np.ndarray:
    """Flags with runs shorter than min_run flipped to their neighbours' value (contact flicker)."""
    out = flags.copy()
    changed = True
    while changed:
        changed = False
        edges = np.flatnonzero(np.diff(out.astype(np.int8))) + 1
        bounds = np.concatenate([[0], edges, [len(out)]])
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            # inner runs only: the first and last run may be short simply because the episode cuts them
            if b - a < min_run and a > 0 and b < len(out):
                out[a:b] = ~out[a:b]
                changed = True
                break
    return out


def _state_picks(state: np.ndarray, min_run: int = 3, min_still: int = 5) -> list[tuple[int, str, float]]:
    """Steps where state dimensions that are often at rest start or stop moving: an object starts to be pushed
    or lifted (contact) or comes to rest (release). Dimensions that move most of the time (the robot itself)
    or never are left out; a start needs >= min_still still steps before it, a stop >= min_still after it."""
    x = state.reshape(len(state), -1).astype(np.float64)
    if len(x) < 2 * min_still + 1:
        return []
    speed = np.abs(np.diff(x, axis=0))
    typical = np.percentile(speed, 95, axis=0)
    moving = speed > np.maximum(0.05 * typical, 1e-9)
    share = moving.mean(axis=0)
    steps: list[int] = []
    for d in np.flatnonzero((share > 0.02) & (share < 0.75) & (typical > 1e-9)):
        flags = _runs_debounced(moving[:, d], min_run)
        edges = np.flatnonzero(np.diff(flags.astype(np.int8))) + 1
        bounds = np.concatenate([[0], edges, [len(flags)]])
        for k, e in enumerate(edges):
            still = (e - bounds[k]) if flags[e] else (bounds[k + 2] - e)
            if still >= min_still:
                steps.append(int(e) + 1)  # speed[i] is the change from step i to i + 1
    if not steps:
        return []
    # transitions of several dimensions within a step of each other are one event; support = how many
    steps.sort()
    out, group = [], [steps[0]]
    for t in steps[1:]:
        if t - group[-1] <= 1:
            group.append(t)
        else:
            out.append((group[0], "state-change", float(len(group))))
            group = [t]
    out.append((group[0], "state-change", float(len(group))))
    return out


def _gripper_spec(attrs: Mapping[str, Any], gripper: tuple[str, int] | None | bool) -> tuple[str, int] | None:
    if gripper is False:
        return None
    if isinstance(gripper, tuple):
        return gripper
    spec = attrs.get("gripper")
    if isinstance(spec, Mapping) and "key" in spec and "dim" in spec:
        return str(spec["key"]), int(spec["dim"])
    if attrs.get("env") in ("lift", "can"):
        return "action", -1  # robosuite's Panda controller puts the gripper command last (-1 open, +1 close)
    return None


def pick_steps(
    episode: Mapping[str, np.ndarray],
    *,
    every: int = 5,
    adaptive: bool = True,
    image_key: str | None = None,
    gripper: tuple[str, int] | None = None,
    min_gap: int | None = None,
    episode_index: int = 0,
    state_key: str = "state",
) -> list[Pick]:
    """The picks of one episode given as arrays (key -> (T, ...))."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    lengths = {len(v) for v in episode.values()}
    if len(lengths) != 1:
        raise ValueError(f"episode arrays differ in length: { {k: len(v) for k, v in episode.items()} }")
    length = lengths.pop()
    if length == 0:
        return []
    gap = max(1, every // 2) if min_gap is None else min_gap
    chosen: dict[int, str] = {t: f"every-{every}" for t in range(0, length, every)}
    chosen.setdefault(length - 1, "last")
    if adaptive:
        candidates: list[tuple[int, str, float]] = []
        if image_key is None:  # "img", else the first (T, H, W, 3) array
            image_key = "img" if "img" in episode else next(
                (k for k, v in episode.items() if np.ndim(v) == 4 and np.shape(v)[-1] == 3), None
            )
        images = episode.get(image_key) if image_key is not None else None
        if images is not None and images.ndim == 4:
            candidates += _image_picks(np.asarray(images))
        skip = None
        if gripper is not None and gripper[0] in episode:
            sig = np.asarray(episode[gripper[0]]).reshape(length, -1)[:, gripper[1]]
            candidates += _gripper_picks(sig.astype(np.float64))
            skip = gripper[1] if gripper[0] == "action" else None
        if "action" in episode:
            candidates += _action_picks(np.asarray(episode["action"]), skip)
        if state_key in episode:
            candidates += _state_picks(np.asarray(episode[state_key]))
        # strongest first inside each reason, reasons by priority, ties by step: fully deterministic
        candidates.sort(key=lambda c: (_PRIORITY[c[1]], -c[2], c[0]))
        taken = np.array(sorted(chosen))
        for t, reason, _ in candidates:
            if t in chosen or np.min(np.abs(taken - t)) < gap:
                continue
            chosen[t] = reason
            taken = np.sort(np.append(taken, t))
    return [Pick(episode_index, t, chosen[t]) for t in sorted(chosen)]


def extract_frames(
    source: EpisodeStore | Mapping[str, np.ndarray],
    every: int = 5,
    adaptive: bool = True,
    *,
    episodes: Sequence[int] | None = None,
    image_key: str | None = None,
    gripper: tuple[str, int] | None | bool = None,
    min_gap: int | None = None,
) -> list[Pick]:
    """Frames to label from a whole store (or only `episodes` of it), or from one episode's arrays.

    `gripper` names the gripper signal as (array key, dimension); default: the store's attrs["gripper"]
    ({"key": ..., "dim": ...}), else ("action", -1) for Lift and Can, else none; False turns it off.
    `image_key`: the images compared for "image-change" (default "img", else the first image array).
    `min_gap`: adaptive picks nearer than this to another pick are dropped (default every // 2, at least 1).
    """
    if isinstance(source, EpisodeStore):
        spec = _gripper_spec(source.attrs, gripper)
        if image_key is None and source.image_keys:
            image_key = "img" if "img" in source.image_keys else source.image_keys[0]
        # read only what the signals need; without adaptive picks only the episode length matters
        keys = [k for k in source.keys if k in (image_key, "action", "state") or (spec is not None and k == spec[0])]
        picks: list[Pick] = []
        for i in range(source.n_episodes) if episodes is None else episodes:
            length = source.episodes[i].length
            arrays = source.episode(i, keys) if adaptive and keys else {"_steps": np.zeros(length)}
            picks += pick_steps(
                arrays, every=every, adaptive=adaptive, image_key=image_key, gripper=spec,
                min_gap=min_gap, episode_index=source.episodes[i].index,
            )
        return picks
    spec = gripper if isinstance(gripper, tuple) else None
    return pick_steps(source, every=every, adaptive=adaptive, image_key=image_key, gripper=spec, min_gap=min_gap)
