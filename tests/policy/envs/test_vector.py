"""Several tasks stepped at once through gymnasium's vector API."""

from __future__ import annotations

import numpy as np
import pytest

from policy.envs import TaskError, make_env, make_vector_env
from policy.envs.vector import TaskEnv


def test_sync_vector_pusht_matches_single_envs() -> None:
    venv = make_vector_env("pusht", 3)
    try:
        obs, _ = venv.reset(seed=10)
        assert obs["state"].shape == (3, 18) and obs["state"].dtype == np.float32
        singles = [make_env("pusht") for _ in range(3)]
        for i, env in enumerate(singles):
            np.testing.assert_array_equal(obs["state"][i], env.reset(10 + i)["state"])
        actions = np.random.default_rng(0).uniform(100, 400, (5, 3, 2)).astype(np.float32)
        for a in actions:
            obs, reward, term, trunc, info = venv.step(a)
            for i, env in enumerate(singles):
                s, r, _, _ = env.step(a[i])
                np.testing.assert_allclose(obs["state"][i], s["state"], atol=1e-5)
                assert reward[i] == pytest.approx(r)
        assert reward.shape == (3,) and term.dtype == bool and not trunc.any()
    finally:
        venv.close()


def test_vector_with_images_and_truncation() -> None:
    venv = make_vector_env("pusht", 2, image_size=24, max_steps=2)
    try:
        obs, _ = venv.reset(seed=0)
        assert obs["image"].shape == (2, 24, 24, 3) and obs["image"].dtype == np.uint8
        venv.step(np.full((2, 2), 256, np.float32))
        _, _, term, trunc, _ = venv.step(np.full((2, 2), 256, np.float32))
        assert trunc.all() and not term.any()
    finally:
        venv.close()


def test_async_vector_pusht() -> None:
    venv = make_vector_env("pusht", 2, asynchronous=True)
    try:
        obs, _ = venv.reset(seed=3)
        np.testing.assert_array_equal(obs["state"][1], make_env("pusht").reset(4)["state"])
        obs, *_ = venv.step(np.full((2, 2), 200, np.float32))
        assert obs["state"].shape == (2, 18)
    finally:
        venv.close()


def test_gymnasium_env_wrapper() -> None:
    env = TaskEnv("pusht", render_size=40)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs) and info == {"success": False}
    assert env.action_space.shape == (2,) and env.render().shape == (40, 40, 3)
    assert env.metadata["render_fps"] == 10


def test_vector_bad_n() -> None:
    with pytest.raises(TaskError, match="positive integer"):
        make_vector_env("pusht", 0)
