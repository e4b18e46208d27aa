"""Push-T through the `gym-pusht` package (its physics, reward and success), behind the Task protocol.

- action: the target position (x, y) in [0, 512]^2 of the PD-driven disk (gym-pusht's own action), 10 Hz.
- obs["state"] (18 float32): the 8 corner keypoints of the T (x0, y0, ..., x7, y7) then the agent position,
  i.e. gym-pusht's `environment_state_agent_pos` (Diffusion Policy's low-dim Push-T observation: keypoints,
  then agent position).
- success: coverage of the goal by the T > 0.95 (gym-pusht's rule); `done` at success or after 300 steps.
- render(size): drawn directly at the asked size with OpenCV in gym-pusht's colours and geometry (the
  package itself always draws 512 x 512 with pygame and resizes, about 2 ms a frame whatever the size);
  `render_backend="pygame"` uses the package's own drawing instead.

Image and world coordinates agree: column = x * size / 512, row = y * size / 512 (gym-pusht's convention,
the goal T sits in the middle of the picture).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

from policy.envs.base import (
    TaskError,
    check_action,
    check_size,
    pack_privileged,
    register_layout,
    unpack_privileged,
)

WORLD = 512.0
AGENT_RADIUS = 15.0
GOAL_POSE = np.array([256.0, 256.0, math.pi / 4])
SUCCESS_COVERAGE = 0.95
# gap (px between the disk's rim and the T) below which the disk counts as touching the T
CONTACT_GAP = 1.0

# The T in the block's own frame (gym-pusht's add_tee with scale 30): a 120 x 30 bar and a 30 x 90 stem.
# Vertex order is pymunk's (Poly.get_vertices), which is the order of gym-pusht's keypoints.
BAR = np.array([(-60.0, 0.0), (60.0, 0.0), (60.0, 30.0), (-60.0, 30.0)])
STEM = np.array([(-15.0, 30.0), (15.0, 30.0), (15.0, 120.0), (-15.0, 120.0)])
# outline of the union of the two rectangles
OUTLINE = np.array(
    [
        (-60.0, 0.0),
        (60.0, 0.0),
        (60.0, 30.0),
        (15.0, 30.0),
        (15.0, 120.0),
        (-15.0, 120.0),
        (-15.0, 30.0),
        (-60.0, 30.0),
    ]
)

register_layout(
    "pusht",
    [
        ("agent_pos", 2),
        ("agent_vel", 2),
        ("block_pos", 2),
        ("block_angle", 1),
        ("block_vel", 2),
        ("block_angvel", 1),
        ("coverage", 1),
        ("gap", 1),
        ("n_contacts", 1),
        ("last_action", 2),
    ],
)

_COLORS = {  # pygame colour names gym-pusht uses, RGB
    "goal": (144, 238, 144),  # LightGreen
    "wall": (211, 211, 211),  # LightGray
    "agent": (65, 105, 225),  # RoyalBlue
    "agent_light": (78, 126, 255),  # gym-pusht's light_color: 1.2 x, clipped
    "block": (119, 136, 153),  # LightSlateGray
    "block_light": (142, 163, 183),
}


def rot(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def to_world(points: np.ndarray, pos: np.ndarray, angle: float) -> np.ndarray:
    return np.asarray(points) @ rot(angle).T + np.asarray(pos)


def to_local(points: np.ndarray, pos: np.ndarray, angle: float) -> np.ndarray:
    return (np.asarray(points) - np.asarray(pos)) @ rot(angle)


def keypoints(pos: np.ndarray, angle: float) -> np.ndarray:
    """The 8 keypoints in gym-pusht's order (bar corners, then stem corners), world frame, (8, 2)."""
    return to_world(np.concatenate([BAR, STEM]), pos, angle)


def _inside_rect(p: np.ndarray, rect: np.ndarray) -> np.ndarray:
    lo, hi = rect.min(axis=0), rect.max(axis=0)
    return np.all((p >= lo) & (p <= hi), axis=-1)


def distance_to_t(points: np.ndarray, pos: np.ndarray, angle: float) -> np.ndarray:
    """Distance from each point to the T (0 inside it), in pixels."""
    p = to_local(np.atleast_2d(points), pos, angle)
    a = OUTLINE
    b = np.roll(OUTLINE, -1, axis=0)
    ab = b - a  # (8, 2)
    ap = p[:, None, :] - a[None]  # (N, 8, 2)
    tt = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    d = np.linalg.norm(ap - tt[..., None] * ab, axis=-1).min(axis=1)
    inside = _inside_rect(p, BAR) | _inside_rect(p, STEM)
    return np.where(inside, 0.0, d)


def render_scene(
    size: int, agent_pos: np.ndarray, block_pos: np.ndarray, block_angle: float, goal: np.ndarray = GOAL_POSE
) -> np.ndarray:
    """Draw the scene at `size` x `size` (supersampled to at least 256 px, then area-averaged)."""
    import cv2

    k = max(1, round(256 / size))
    big = size * k
    scale = big / WORLD
    shift = 4
    one = 1 << shift

    def px(points: np.ndarray) -> np.ndarray:
        return np.round(np.asarray(points) * scale * one).astype(np.int32).reshape(-1, 1, 2)

    img = np.full((big, big, 3), 255, np.uint8)
    goal_pts = [px(to_world(r, goal[:2], goal[2])) for r in (BAR, STEM)]
    cv2.fillPoly(img, goal_pts, _COLORS["goal"], cv2.LINE_AA, shift)
    line = max(1, round(4 * scale))
    for a, b in (((5, 506), (5, 5)), ((5, 5), (506, 5)), ((506, 5), (506, 506)), ((5, 506), (506, 506))):
        pa, pb = px(np.array([a, b], float))[:, 0]
        cv2.line(img, tuple(pa), tuple(pb), _COLORS["wall"], line, cv2.LINE_AA, shift)
    centre = tuple(px(np.asarray(agent_pos, float))[0, 0])
    cv2.circle(img, centre, round(AGENT_RADIUS * scale * one), _COLORS["agent"], -1, cv2.LINE_AA, shift)
    cv2.circle(
        img, centre, round((AGENT_RADIUS - 4) * scale * one), _COLORS["agent_light"], -1, cv2.LINE_AA, shift
    )
    block_pts = [px(to_world(r, block_pos, block_angle)) for r in (BAR, STEM)]
    cv2.fillPoly(img, block_pts, _COLORS["block_light"], cv2.LINE_AA, shift)
    cv2.polylines(img, block_pts, True, _COLORS["block"], line, cv2.LINE_AA, shift)
    if k > 1:
        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    return img


def make_gym_pusht(obs_type: str) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from gym_pusht.envs.pusht import PushTEnv
    return PushTEnv(obs_type=obs_type, render_mode="rgb_array")


class PushTTask:
    """Push-T (gym-pusht 0.1.8) as a Task. One instance is one simulator; not thread-safe."""

    name = "pusht"
    action_dim = 2
    state_dim = 18
    fps = 10

    def __init__(
        self, image_size: int | None = None, max_steps: int = 300, render_backend: str = "fast"
    ) -> None:
        if render_backend not in ("fast", "pygame"):
            raise TaskError(f"pusht: render_backend must be 'fast' or 'pygame', got {render_backend!r}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise TaskError(f"pusht: max_steps must be a positive integer, got {max_steps!r}")
        self.image_size = None if image_size is None else check_size(image_size, "image_size")
        self.max_steps = max_steps
        self.render_backend = render_backend
        self.action_low = np.zeros(2, np.float32)
        self.action_high = np.full(2, WORLD, np.float32)
        self._env = make_gym_pusht("environment_state_agent_pos")
        self._t = 0
        self._ready = False
        self._coverage = 0.0
        self._n_contacts = 0
        self._last_action = np.full(2, np.nan)

    # -- protocol --------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        if seed is not None and (
            isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0
        ):
            raise TaskError(f"pusht: seed must be a non-negative integer or None, got {seed!r}")
        self._env.reset(seed=None if seed is None else int(seed))
        self._t = 0
        self._ready = True
        self._n_contacts = 0
        self._coverage = float(self._env._get_coverage())
        self._last_action = np.asarray(self._env.agent.position, float)
        return self._obs()

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, dict[str, Any]]:
        if not self._ready:
            raise TaskError("pusht: step() before reset()")
        a = np.clip(check_action(self.name, action, 2), 0.0, WORLD)
        _, reward, _, _, info = self._env.step(a)
        self._t += 1
        self._coverage = float(info["coverage"])
        self._n_contacts = int(info["n_contacts"])
        self._last_action = a
        success = self.success
        done = success or self._t >= self.max_steps
        out = {
            "success": success,
            "coverage": self._coverage,
            "t": self._t,
            "truncated": not success and done,
        }
        return self._obs(), float(reward), done, out

    def render(self, size: int) -> np.ndarray:
        size = check_size(size)
        if self.render_backend == "pygame":
            import cv2

            screen = self._env._draw()
            img = np.transpose(np.array(__import__("pygame").surfarray.pixels3d(screen)), (1, 0, 2))
            return np.ascontiguousarray(cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA))
        e = self._env
        return render_scene(
            size, np.asarray(e.agent.position), np.asarray(e.block.position), float(e.block.angle)
        )

    def privileged(self) -> dict[str, np.ndarray]:
        if not self._ready:
            raise TaskError("pusht: privileged() before reset()")
        e = self._env
        agent = np.asarray(e.agent.position, float)
        block = np.asarray(e.block.position, float)
        angle = float(e.block.angle)
        gap = float(distance_to_t(agent, block, angle)[0]) - AGENT_RADIUS
        return {
            "agent_pos": agent,
            "agent_vel": np.asarray(e.agent.velocity, float),
            "block_pos": block,
            "block_angle": np.array([angle]),
            "block_vel": np.asarray(e.block.velocity, float),
            "block_angvel": np.array([float(e.block.angular_velocity)]),
            "coverage": np.array([self._coverage]),
            "gap": np.array([gap]),
            "n_contacts": np.array([float(self._n_contacts)]),
            "last_action": self._last_action.astype(float),
        }

    def sim_state(self) -> np.ndarray:
        return pack_privileged(self.name, self.privileged())

    def restore(self, sim_state: np.ndarray) -> dict[str, np.ndarray]:
        """Put the simulator in a stored state (poses and velocities; the step counter is kept).

        Unlike gym-pusht's reset_to_state this sets the angle before the position, so the pose is exact.
        Contact caches are not part of the state: a restored run matches the original to about 1e-6 px.
        """
        if not self._ready:
            self.reset(0)
        p = unpack_privileged(self.name, sim_state)
        e = self._env
        e.agent.position = tuple(p["agent_pos"])
        e.agent.velocity = tuple(p["agent_vel"])
        e.block.angle = float(p["block_angle"][0])
        e.block.position = tuple(p["block_pos"])
        e.block.velocity = tuple(p["block_vel"])
        e.block.angular_velocity = float(p["block_angvel"][0])
        e.space.reindex_shapes_for_body(e.agent)
        e.space.reindex_shapes_for_body(e.block)
        self._coverage = float(e._get_coverage())
        self._n_contacts = int(p["n_contacts"][0])
        self._last_action = p["last_action"].copy()
        return self._obs()

    @property
    def success(self) -> bool:
        return self._ready and self._coverage > SUCCESS_COVERAGE

    @property
    def t(self) -> int:
        return self._t

    def close(self) -> None:
        self._env.close()

    # -- helpers ---------------------------------------------------------------------------------------
    def _obs(self) -> dict[str, np.ndarray]:
        e = self._env
        kp = e.get_keypoints(e._block_shapes).reshape(-1)
        state = np.concatenate([kp, np.asarray(e.agent.position, float)]).astype(np.float32)
        obs = {"state": state}
        if self.image_size is not None:
            obs["image"] = self.render(self.image_size)
        return obs

    def __repr__(self) -> str:
        return f"PushTTask(image_size={self.image_size}, max_steps={self.max_steps})"
