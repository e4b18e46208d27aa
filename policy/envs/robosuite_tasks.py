"""robosuite Lift ("lift") and PickPlaceCan ("can") with a Panda arm, behind the Task protocol.

- action (7 float, in [-1, 1]): OSC_POSE deltas (dx, dy, dz in units of 5 cm, droll, dpitch, dyaw in units of
  0.5 rad, base frame) and the gripper (-1 open, +1 close): robosuite's default Panda controller. 20 Hz.
- obs["state"]: robomimic's low-dim observation: the object state (lift: cube position, quaternion xyzw,
  gripper-to-cube vector, 10 values; can: 14 values), then eef position (3), eef quaternion (4), finger
  positions (2). Lift: 19 values, can: 23.
- success: robosuite's own `_check_success` (lift: cube 4 cm above the table; can: can in its bin and the
  gripper away from it); `done` at success or after `max_steps` (400, robomimic's rollout horizon).
- render(size): the `agentview` camera rendered on demand (no camera observation inside robosuite, so steps
  without an image cost physics only), flipped upright (MuJoCo renders bottom-up); shadows and reflections
  are off (they double render time on CPU and add nothing for a classifier).

MuJoCo picks its GL back end when it is first imported: this module sets MUJOCO_GL=osmesa (CPU) when it is
unset, so import it (or `policy.envs`) before anything imports mujoco; set MUJOCO_GL=egl on a GPU machine.
"""

from __future__ import annotations

import logging
import math
import os
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from policy.envs.base import (  # noqa: E402
    TaskError,
    check_action,
    check_size,
    pack_privileged,
    register_layout,
    unpack_privileged,
)

# MuJoCo's flattened state (time, qpos, qvel) for each task: Panda 7 + 2 fingers, plus one free joint per object
_MJ_STATE_SIZE = {"lift": 1 + 16 + 15, "can": 1 + (9 + 4 * 7) + (9 + 4 * 6)}
_ENV_CLASS = {"lift": "Lift", "can": "PickPlaceCan"}
_OBJECT_STATE_SIZE = {"lift": 10, "can": 14}
CAMERA = "agentview"

for _name in _ENV_CLASS:
    register_layout(
        _name,
        [
            ("eef_pos", 3),
            ("eef_quat", 4),  # xyzw, robosuite's convention
            ("eef_yaw", 1),
            ("gripper_qpos", 2),
            ("gripper_cmd", 1),  # last gripper action, -1 open .. +1 close
            # the gripper model's rate-limited finger command (robosuite state outside MuJoCo)
            ("gripper_act", 2),
            ("ctrl_rest_qpos", 7),  # the arm controller's nullspace posture (the episode's initial joints)
            ("obj_pos", 3),
            ("obj_quat", 4),
            ("obj_yaw", 1),
            ("grasp", 1),  # robosuite's _check_grasp: both finger pads touch the object
            ("table_z", 1),
            # lift: 4 cm above where the cube lies; can: a reachable point in its bin quadrant
            ("target_pos", 3),
            ("success", 1),
            ("mj_state", _MJ_STATE_SIZE[_name]),
        ],
    )


def _quiet_robosuite() -> None:
    # robosuite logs a "no private macro file" warning at import and an INFO line per controller load
    logger = logging.getLogger("robosuite_logs")

    class _OnlyErrors(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            return record.levelno >= logging.ERROR

    if not any(isinstance(f, _OnlyErrors) for f in logger.filters):
        logger.addFilter(_OnlyErrors())


def yaw_of_matrix(m: np.ndarray) -> float:
    m = np.asarray(m).reshape(3, 3)
    return math.atan2(m[1, 0], m[0, 0])


def yaw_of_quat_xyzw(q: np.ndarray) -> float:
    x, y, z, w = (float(v) for v in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class RobosuiteTask:
    """robosuite Lift or PickPlaceCan (Panda, OSC_POSE) as a Task. Building one takes a few seconds."""

    action_dim = 7
    fps = 20

    def __init__(self, name: str = "lift", image_size: int | None = None, max_steps: int = 400) -> None:
        if name not in _ENV_CLASS:
            raise TaskError(f"unknown robosuite task {name!r} (known: {', '.join(_ENV_CLASS)})")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise TaskError(f"{name}: max_steps must be a positive integer, got {max_steps!r}")
        self.name = name
        self.image_size = None if image_size is None else check_size(image_size, "image_size")
        self.max_steps = max_steps
        self.state_dim = _OBJECT_STATE_SIZE[name] + 9
        self.action_low = -np.ones(7, np.float32)
        self.action_high = np.ones(7, np.float32)
        _quiet_robosuite()
        try:
            import robosuite
            from robosuite.controllers import load_composite_controller_config
        except ImportError as exc:  # pragma: no cover - robosuite is part of the test install
            raise TaskError(
                f"{name} needs robosuite and mujoco==3.3.7 (pip install '.[lift]'): {exc}"
            ) from None
        logging.getLogger("robosuite_logs").setLevel(logging.WARNING)
        self._env = robosuite.make(
            _ENV_CLASS[name],
            robots="Panda",
            controller_configs=load_composite_controller_config(robot="Panda"),
            has_renderer=False,
            has_offscreen_renderer=True,
            use_camera_obs=False,
            use_object_obs=True,
            reward_shaping=False,
            control_freq=self.fps,
            horizon=10**9,
            ignore_done=True,
            hard_reset=False,  # a hard reset rebuilds the model: ~2 s instead of ~30 ms
            camera_names=CAMERA,
        )
        self._robot = self._env.robots[0]
        self._arm = self._robot.arms[0]
        self._t = 0
        self._ready = False
        self._obs_raw: dict[str, Any] = {}
        self._gripper_cmd = -1.0
        self._success = False
        if name == "lift":
            self._obj = self._env.cube
            self._obj_body = self._env.cube_body_id
        else:
            self._obj = self._env.objects[self._env.object_id]
            self._obj_body = self._env.obj_body_id[self._obj.name]
        self._target = np.zeros(3)
        n_state = len(self._env.sim.get_state().flatten())
        if n_state != _MJ_STATE_SIZE[name]:  # another robosuite version: the stored layout would not fit
            raise TaskError(f"{name}: MuJoCo state has {n_state} values, expected {_MJ_STATE_SIZE[name]}")

    # -- protocol --------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        if seed is not None and (
            isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0
        ):
            raise TaskError(f"{self.name}: seed must be a non-negative integer or None, got {seed!r}")
        # robosuite draws placements and joint noise from env.rng, shared by reference with its samplers:
        # re-seed that one generator in place
        self._env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        self._obs_raw = self._env.reset()
        self._no_shadows()
        self._t = 0
        self._ready = True
        self._gripper_cmd = -1.0
        self._success = bool(self._env._check_success())
        self._target = self._target_pos()
        return self._obs()

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, dict[str, Any]]:
        if not self._ready:
            raise TaskError(f"{self.name}: step() before reset()")
        a = np.clip(check_action(self.name, action, 7), -1.0, 1.0)
        self._obs_raw, reward, _, _ = self._env.step(a)
        self._t += 1
        self._gripper_cmd = float(a[6])
        self._success = bool(self._env._check_success())
        done = self._success or self._t >= self.max_steps
        info = {"success": self._success, "t": self._t, "truncated": not self._success and done}
        return self._obs(), float(reward), done, info

    def render(self, size: int) -> np.ndarray:
        size = check_size(size)
        if not self._ready:
            raise TaskError(f"{self.name}: render() before reset()")
        img = self._env.sim.render(camera_name=CAMERA, width=size, height=size)
        return np.ascontiguousarray(img[::-1])

    def privileged(self) -> dict[str, np.ndarray]:
        if not self._ready:
            raise TaskError(f"{self.name}: privileged() before reset()")
        env, sim = self._env, self._env.sim
        site = self._robot.eef_site_id[self._arm]
        obj_quat = np.asarray(sim.data.body_xquat[self._obj_body], float)  # wxyz
        obj_quat = np.roll(obj_quat, -1)
        return {
            "eef_pos": np.asarray(sim.data.site_xpos[site], float).copy(),
            "eef_quat": np.asarray(self._obs_raw[f"{self._robot.robot_model.naming_prefix}eef_quat"], float),
            "eef_yaw": np.array([yaw_of_matrix(sim.data.site_xmat[site])]),
            "gripper_qpos": np.asarray(
                self._obs_raw[f"{self._robot.robot_model.naming_prefix}gripper_qpos"], float
            ),
            "gripper_cmd": np.array([self._gripper_cmd]),
            "ctrl_rest_qpos": np.asarray(self._arm_controller().initial_joint, float).copy(),
            "gripper_act": np.broadcast_to(np.asarray(self._gripper().current_action, float), (2,)).copy(),
            "obj_pos": np.asarray(sim.data.body_xpos[self._obj_body], float).copy(),
            "obj_quat": obj_quat,
            "obj_yaw": np.array([yaw_of_quat_xyzw(obj_quat)]),
            "grasp": np.array([float(env._check_grasp(gripper=self._robot.gripper, object_geoms=self._obj))]),
            "table_z": np.array([self._table_z()]),
            "target_pos": self._target.copy(),
            "success": np.array([float(self._success)]),
            "mj_state": np.asarray(sim.get_state().flatten(), float),
        }

    def sim_state(self) -> np.ndarray:
        return pack_privileged(self.name, self.privileged())

    def restore(self, sim_state: np.ndarray) -> dict[str, np.ndarray]:
        """Put MuJoCo in a stored state (qpos, qvel); controller goals restart from there."""
        if not self._ready:
            self.reset(0)
        p = unpack_privileged(self.name, sim_state)
        sim = self._env.sim
        sim.set_state_from_flattened(p["mj_state"])
        sim.forward()
        self._gripper().current_action = p["gripper_act"].copy()
        self._arm_controller().update_initial_joints(p["ctrl_rest_qpos"].copy())
        self._obs_raw = self._env._get_observations(force_update=True)
        self._gripper_cmd = float(p["gripper_cmd"][0])
        self._target = p["target_pos"].copy()
        self._success = bool(self._env._check_success())
        return self._obs()

    @property
    def success(self) -> bool:
        return self._ready and self._success

    @property
    def t(self) -> int:
        return self._t

    def close(self) -> None:
        self._env.close()

    # -- helpers ---------------------------------------------------------------------------------------
    def _arm_controller(self) -> Any:
        return self._robot.part_controllers[self._arm]

    def _gripper(self) -> Any:
        return self._robot.gripper[self._arm]

    def _no_shadows(self) -> None:
        model = self._env.sim.model._model
        model.light_castshadow[:] = 0
        model.mat_reflectance[:] = 0.0

    def _table_z(self) -> float:
        if self.name == "lift":
            return float(self._env.model.mujoco_arena.table_offset[2])
        return float(self._env.bin1_pos[2])

    def _target_pos(self) -> np.ndarray:
        if self.name == "lift":
            pos = np.asarray(self._env.sim.data.body_xpos[self._obj_body], float).copy()
            pos[2] = self._table_z() + 0.04  # _check_success's height
            return pos
        # the env's own placement is the middle of the can's bin quadrant, at the edge of the Panda's reach;
        # success only asks for the can anywhere inside that quadrant, so aim 5.5 cm in from its nearest corner
        env = self._env
        lo = np.array([env.bin2_pos[0], env.bin2_pos[1]], float)
        if env.object_id in (0, 2):
            lo[0] -= env.bin_size[0] / 2
        if env.object_id < 2:
            lo[1] -= env.bin_size[1] / 2
        return np.array([lo[0] + 0.055, lo[1] + 0.055, env.bin2_pos[2]])

    def _obs(self) -> dict[str, np.ndarray]:
        raw = self._obs_raw
        pre = self._robot.robot_model.naming_prefix
        state = np.concatenate(
            [
                np.asarray(raw["object-state"], float),
                np.asarray(raw[f"{pre}eef_pos"], float),
                np.asarray(raw[f"{pre}eef_quat"], float),
                np.asarray(raw[f"{pre}gripper_qpos"], float),
            ]
        ).astype(np.float32)
        obs = {"state": state}
        if self.image_size is not None:
            obs["image"] = self.render(self.image_size)
        return obs

    def __repr__(self) -> str:
        return f"RobosuiteTask({self.name!r}, image_size={self.image_size}, max_steps={self.max_steps})"
