"""Fixtures for the simulated-task tests: one robosuite Lift per module (building one takes seconds)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from policy.envs import make_env


@pytest.fixture(scope="module")
def lift() -> Iterator:
    env = make_env("lift")  # no image observation: renders cost more than physics
    yield env
    env.close()


@pytest.fixture()
def pusht() -> Iterator:
    env = make_env("pusht")
    yield env
    env.close()
