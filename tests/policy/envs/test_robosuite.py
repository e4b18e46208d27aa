"""robosuite Lift (and PickPlaceCan) behind the Task protocol. Lift steps cost tens of ms: keep these short."""

from __future__ import annotations

import numpy as np
import pytest

from policy.envs import TaskError, make_env, oracle, unpack_privileged
from policy.experts import make_expert
from policy.record import run_episode

pytestmark = pytest.mark.lift


def test_lift_protocol_shapes(lift) -> None:
    assert (lift.name, lift.action_dim, lift.state_dim, lift.fps, lift.max_steps) == ("lift", 7, 19, 20, 400)
    obs = lift.reset(0)
    assert set(obs) == {"state"}
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (19,)
    obs, reward, done, info = lift.step(np.zeros(7))
    assert obs["state"].shape == (19,) and reward == 0.0 and not done and info["success"] is False
    # robomimic's layout: object state first (cube position), the eef position after it
    p = lift.privileged()
    np.testing.assert_allclose(obs["state"][:3], p["obj_pos"], atol=1e-5)
    np.testing.assert_allclose(obs["state"][10:13], p["eef_pos"], atol=1e-5)


def test_lift_render_is_upright(lift) -> None:
    lift.reset(0)
    img = lift.render(64).astype(float)
    assert img.shape == (64, 64, 3) and lift.render(32).dtype == np.uint8
    # agentview upright: the white table fills the bottom, the floor and the robot base the top
    assert img[-12:].mean() > 200 > img[:8].mean() + 40
    # the red cube lies in the middle of the table
    mid = img[24:48, 16:48]
    red = (mid[..., 0] > 120) & (mid[..., 1] < 80) & (mid[..., 2] < 80)
    assert red.sum() >= 4


def test_lift_seeding_is_deterministic(lift) -> None:
    a = lift.reset(3)["state"]
    sa = lift.sim_state()
    b = lift.reset(3)["state"]
    c = lift.reset(4)["state"]
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(sa, lift.reset(3) and lift.sim_state())
    assert np.abs(a[:3] - c[:3]).max() > 1e-3  # the cube starts elsewhere


def test_lift_restore_continues_the_same_way(lift) -> None:
    lift.reset(5)
    expert = make_expert("lift", 5)
    for _ in range(12):
        lift.step(expert.act(lift))
    saved = lift.sim_state()
    moves = np.random.default_rng(0).uniform(-0.5, 0.5, (4, 7)).astype(np.float32)
    ref = [lift.step(a)[0]["state"] for a in moves]
    lift.reset(9)
    lift.restore(saved)
    again = [lift.step(a)[0]["state"] for a in moves]
    np.testing.assert_allclose(np.stack(again), np.stack(ref), atol=2e-3)


def test_lift_expert_succeeds_and_phases_run_in_order(lift) -> None:
    for seed in (0, 1):
        data, info = run_episode(lift, make_expert("lift", seed), seed, image_size=None)
        assert info["success"], f"seed {seed}: no lift in {info['length']} steps"
        assert info["success_step"] < 120
        letters = "".join(oracle.PHASE_LETTERS[i] for i in data["phase"])
        order = [s[0] for s in oracle.segments(letters)]
        assert order in (["I", "N", "G", "E"], ["N", "G", "E"]), letters
        # the stored phases are the oracle's, recomputed from the stored privileged vectors
        assert oracle.label("lift", data["sim_state"]) == letters


def test_lift_privileged_round_trip(lift) -> None:
    lift.reset(1)
    p = lift.privileged()
    q = unpack_privileged("lift", lift.sim_state())
    for k in p:
        np.testing.assert_allclose(q[k], p[k])
    assert 0.0 < p["eef_pos"][2] - p["table_z"][0] < 0.5


def test_lift_bad_action(lift) -> None:
    lift.reset(0)
    with pytest.raises(TaskError, match="7 values"):
        lift.step(np.zeros(6))


def test_can_expert_places_the_can() -> None:
    env = make_env("can")
    try:
        assert env.state_dim == 23
        env.reset(0)
        expert = make_expert("can", 0)
        for _ in range(env.max_steps):
            _, _, done, info = env.step(expert.act(env))
            if done:
                break
        assert info["success"], f"no placement in {env.t} steps"
    finally:
        env.close()
