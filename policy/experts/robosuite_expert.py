"""Scripted Lift and PickPlaceCan experts for the robosuite tasks (OSC_POSE deltas + gripper).

Each call to `act(env)` reads the task's privileged state and picks its stage from it (hover above the object,
descend, close, lift, carry, release), so the expert can take over from any state (DAgger relabelling). The
little it remembers (a waypoint visited, how long it has been closing) only shapes the path, and `reset` clears it.

Randomness, drawn per episode from the expert's seed: hover height, approach speed, an optional detour
waypoint on the way to the hover point, the grasp offset, the lift height, plus small per-step speed noise.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

POS_SCALE = 0.05  # metres per unit of position action (robosuite's default Panda OSC_POSE output_max)
ROT_SCALE = 0.5  # radians per unit of rotation action


def _wrap(angle: float, period: float) -> float:
    return (angle + period / 2) % period - period / 2


class RobosuiteExpert:
    """Scripted pick (and place) expert; `name` is the task it drives ("lift" or "can")."""

    def __init__(self, task: str = "lift", seed: int = 0) -> None:
        self.task = task
        self.name = f"scripted-{task}"
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        r = self.rng
        # above the object's centre; a can stands 12 cm tall, a cube 4 cm
        self.hover_h = float(r.uniform(0.05, 0.12) if self.task == "lift" else r.uniform(0.11, 0.16))
        self.gain = float(r.uniform(0.6, 1.0))
        # grasp height from the object's centre: a cube low, a can above its middle (the fingertips reach
        # about 4 cm below the grip site and would hit the bin floor)
        dz = r.uniform(-0.012, -0.002) if self.task == "lift" else r.uniform(0.01, 0.025)
        self.grasp_off = np.array([*r.uniform(-0.004, 0.004, 2), dz])
        self.lift_h = float(r.uniform(0.08, 0.15))
        self.carry_h = float(r.uniform(0.2, 0.26))  # the can clears the bin walls
        self.drop_off = np.array([*r.uniform(-0.015, 0.015, 2), 0.0])
        self.use_detour = bool(r.random() < 0.5)
        self.detour = np.array([*r.uniform(-0.08, 0.08, 2), r.uniform(0.03, 0.1)])
        self.detour_done = not self.use_detour
        self.closing_steps = 0
        self.speed_noise = float(r.uniform(0.05, 0.15))

    # -- control helpers -------------------------------------------------------------------------------
    def _move(
        self, p: dict[str, np.ndarray], target: np.ndarray, gripper: float, gain: float | None = None
    ) -> np.ndarray:
        g = self.gain if gain is None else gain
        delta = (np.asarray(target) - p["eef_pos"]) / POS_SCALE * g
        delta *= 1.0 + self.speed_noise * self.rng.standard_normal()
        pos = np.clip(delta, -1.0, 1.0)
        rot = self._rotation(p)
        return np.concatenate([pos, rot, [gripper]]).astype(np.float32)

    def _rotation(self, p: dict[str, np.ndarray]) -> np.ndarray:
        # keep the gripper pointing down and its fingers square to the object (a cube is the same every 90 deg)
        x, y, z, w = p["eef_quat"]
        # the eef frame's z axis in the world frame (third column of the rotation matrix)
        z_axis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        down = np.array([0.0, 0.0, -1.0])
        tilt_axis = np.cross(z_axis, down)
        s = np.linalg.norm(tilt_axis)
        tilt = tilt_axis / s * math.atan2(s, float(np.dot(z_axis, down))) if s > 1e-9 else np.zeros(3)
        yaw_err = _wrap(float(p["obj_yaw"][0] - p["eef_yaw"][0]), math.pi / 2) if self.task == "lift" else 0.0
        rot = tilt + np.array([0.0, 0.0, yaw_err])
        return np.clip(rot / ROT_SCALE * 1.0, -1.0, 1.0)

    # -- policy ----------------------------------------------------------------------------------------
    def act(self, env: Any) -> np.ndarray:
        p = env.privileged()
        eef, obj = p["eef_pos"], p["obj_pos"]
        closed = p["gripper_cmd"][0] > 0
        grasp = p["grasp"][0] > 0.5
        success = p["success"][0] > 0.5
        xy_err = float(np.linalg.norm((obj - eef)[:2]))
        yaw_ok = (
            self.task != "lift" or abs(_wrap(float(p["obj_yaw"][0] - p["eef_yaw"][0]), math.pi / 2)) < 0.12
        )

        if self.task == "lift":
            if success or (grasp and closed):
                self.closing_steps = 0
                up = np.array([obj[0], obj[1], p["table_z"][0] + 0.02 + self.lift_h])
                return self._move(p, up, 1.0)
        else:
            carry = self._carry(p, grasp, closed, success)
            if carry is not None:
                return carry

        grasp_point = obj + self.grasp_off
        at_grasp = xy_err < 0.01 and abs(eef[2] - grasp_point[2]) < 0.012
        if closed and at_grasp and self.closing_steps < 15:
            self.closing_steps += 1  # fingers take a few steps to close on the object
            return self._move(p, grasp_point, 1.0, gain=0.5)
        self.closing_steps = 0
        hover = obj + np.array([0.0, 0.0, self.hover_h])
        if (
            xy_err < (0.012 if closed or eef[2] < hover[2] - 0.02 else 0.007)
            and yaw_ok
            and eef[2] < hover[2] + 0.03
            and not closed
        ):
            self.detour_done = True
            if abs(eef[2] - grasp_point[2]) < 0.006 and xy_err < 0.006:
                return self._move(p, grasp_point, 1.0)  # start closing next step
            return self._move(p, grasp_point, -1.0)
        if eef[2] < obj[2] + 0.03 and xy_err > 0.02:
            # low and off to the side: rise first so the fingers do not sweep the object away
            return self._move(p, np.array([eef[0], eef[1], hover[2]]), -1.0)
        if not self.detour_done:
            way = hover + self.detour
            if np.linalg.norm(way - eef) < 0.03:
                self.detour_done = True
            else:
                return self._move(p, way, -1.0)
        return self._move(p, hover, -1.0)

    def _carry(self, p: dict[str, np.ndarray], grasp: bool, closed: bool, success: bool) -> np.ndarray | None:
        """PickPlaceCan after the grasp: lift, carry over the bin, lower, let go, back away."""
        eef, obj = p["eef_pos"], p["obj_pos"]
        target = p["target_pos"] + self.drop_off
        carry_z = target[2] + self.carry_h
        over_bin = float(np.linalg.norm((target - obj)[:2])) < 0.03
        if success or (over_bin and not closed):
            # let go (or have let go) over the bin: back away upwards, slowly while the fingers open
            return self._move(p, np.array([eef[0], eef[1], carry_z + 0.05]), -1.0, gain=0.3)
        if not (grasp and closed):
            return None
        self.closing_steps = 0
        if not over_bin:
            if eef[2] < carry_z - 0.03 and float(np.linalg.norm((target - eef)[:2])) > 0.1:
                return self._move(p, np.array([eef[0], eef[1], carry_z]), 1.0)
            return self._move(p, np.array([target[0], target[1], carry_z]), 1.0)
        release_z = target[2] + 0.1
        if eef[2] > release_z + 0.01:
            return self._move(p, np.array([target[0], target[1], release_z]), 1.0)
        return self._move(p, np.array([target[0], target[1], release_z]), -1.0)
