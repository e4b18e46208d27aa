"""Push-T through gym-pusht behind the Task protocol: observation, rendering, seeding, restore, errors."""

from __future__ import annotations

import numpy as np
import pytest

from policy.envs import TaskError, make_env, pack_privileged, unpack_privileged
from policy.envs.pusht import AGENT_RADIUS, distance_to_t, keypoints


def test_reset_step_shapes_and_protocol(pusht) -> None:
    assert (pusht.name, pusht.max_steps, pusht.action_dim, pusht.state_dim, pusht.fps) == (
        "pusht",
        300,
        2,
        18,
        10,
    )
    obs = pusht.reset(0)
    assert set(obs) == {"state"}
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (18,)
    obs, reward, done, info = pusht.step(np.array([256.0, 256.0]))
    assert obs["state"].shape == (18,) and isinstance(reward, float) and 0.0 <= reward <= 1.0
    assert done is False and info["success"] is False and pusht.t == 1


def test_state_is_keypoints_then_agent_position(pusht) -> None:
    obs = pusht.reset(5)
    p = pusht.privileged()
    kp = keypoints(p["block_pos"], float(p["block_angle"][0]))
    np.testing.assert_allclose(obs["state"][:16], kp.reshape(-1), atol=1e-3)
    np.testing.assert_allclose(obs["state"][16:], p["agent_pos"], atol=1e-4)


def test_image_observation_and_render_sizes() -> None:
    env = make_env("pusht", image_size=96)
    obs = env.reset(1)
    assert obs["image"].shape == (96, 96, 3) and obs["image"].dtype == np.uint8
    for size in (32, 96, 256):
        img = env.render(size)
        assert img.shape == (size, size, 3) and img.dtype == np.uint8


def _place(env, agent: tuple[float, float], block: tuple[float, float], angle: float) -> None:
    env.reset(0)
    p = unpack_privileged("pusht", env.sim_state())
    p["agent_pos"][:] = agent
    p["block_pos"][:] = block
    p["block_angle"][:] = angle
    env.restore(pack_privileged("pusht", p))


def _blue(img: np.ndarray) -> np.ndarray:
    img = img.astype(int)
    return (img[..., 2] > 200) & (img[..., 0] < 120)


def test_render_is_upright_and_matches_gym_pusht_drawing(pusht) -> None:
    # disk near the top-left corner, the T low on the right: world y grows downwards in the picture
    _place(pusht, agent=(100.0, 60.0), block=(380.0, 380.0), angle=0.0)
    img = pusht.render(128)
    blue = _blue(img)
    rows, cols = np.nonzero(blue)
    assert blue.sum() > 20
    assert rows.mean() == pytest.approx(60 * 128 / 512, abs=2) and cols.mean() == pytest.approx(
        100 * 128 / 512, abs=2
    )
    # the goal T (LightGreen) covers the middle of the picture; the corners are white background
    r, g, b = img[64, 64].astype(int)
    assert g > 200 and r < 170 and b < 170
    assert img[20, 120].min() > 240
    # the same scene through the package's own pygame drawing
    pusht.render_backend = "pygame"
    ref = pusht.render(128)
    pusht.render_backend = "fast"
    assert np.abs(img.astype(int) - ref).mean() < 4.0
    assert (_blue(ref) & blue).sum() > 0.7 * blue.sum()


def test_same_seed_same_episode_other_seed_other_start(pusht) -> None:
    actions = np.random.default_rng(0).uniform(100, 400, (20, 2))

    def run(seed: int) -> np.ndarray:
        obs = [pusht.reset(seed)["state"]]
        for a in actions:
            obs.append(pusht.step(a)[0]["state"])
        return np.stack(obs)

    a, b, c = run(7), run(7), run(8)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a[0] - c[0]).max() > 1.0


def test_restore_puts_the_simulator_back(pusht) -> None:
    pusht.reset(11)
    rng = np.random.default_rng(1)
    for a in rng.uniform(150, 350, (15, 2)):
        pusht.step(a)
    saved = pusht.sim_state()
    follow = rng.uniform(150, 350, (10, 2))
    ref = [pusht.step(a)[0]["state"] for a in follow]
    pusht.reset(99)  # somewhere else entirely
    pusht.restore(saved)
    np.testing.assert_allclose(pusht.sim_state(), saved, atol=1e-9)
    again = [pusht.step(a)[0]["state"] for a in follow]
    np.testing.assert_allclose(np.stack(again), np.stack(ref), atol=1e-3)


def test_privileged_round_trip_and_gap(pusht) -> None:
    pusht.reset(2)
    p = pusht.privileged()
    q = unpack_privileged("pusht", pusht.sim_state())
    assert set(q) == set(p)
    for k in p:
        np.testing.assert_allclose(q[k], p[k])
    d = distance_to_t(p["agent_pos"], p["block_pos"], float(p["block_angle"][0]))[0]
    assert p["gap"][0] == pytest.approx(d - AGENT_RADIUS)


def test_success_and_done_at_the_goal(pusht) -> None:
    pusht.reset(0)
    s = pusht.sim_state().copy()
    goal = unpack_privileged("pusht", s)
    goal["block_pos"][:] = (256.0, 256.0)
    goal["block_angle"][:] = np.pi / 4
    goal["agent_pos"][:] = (60.0, 60.0)
    pusht.restore(pack_privileged("pusht", goal))
    assert pusht.success
    _, reward, done, info = pusht.step(np.array([60.0, 60.0]))
    assert done and info["success"] and reward == pytest.approx(1.0)


def test_step_limit_ends_the_episode() -> None:
    env = make_env("pusht", max_steps=3)
    env.reset(0)
    dones = [env.step(np.array([10.0, 10.0]))[2] for _ in range(3)]
    assert dones == [False, False, True]


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda e: e.step([1.0, 2.0, 3.0]), "2 values"),
        (lambda e: e.step([np.nan, 2.0]), "NaN"),
        (lambda e: e.step("left"), "action"),
        (lambda e: e.render(3), "size"),
        (lambda e: e.reset(-1), "seed"),
    ],
)
def test_bad_input_is_one_clear_error(pusht, call, match) -> None:
    pusht.reset(0)
    with pytest.raises(TaskError, match=match):
        call(pusht)


def test_unknown_task_and_step_before_reset() -> None:
    with pytest.raises(TaskError, match="unknown task 'cartpole'"):
        make_env("cartpole")
    env = make_env("pusht")
    with pytest.raises(TaskError, match="before reset"):
        env.step([0.0, 0.0])
