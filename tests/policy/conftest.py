"""Fixtures for the policy tests: small synthetic episode stores (the tiny network is tests/support/policy.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from policy.episodes import EpisodeWriter


def write_synthetic(path: Path, *, episodes: int = 6, state_dim: int = 4, action_dim: int = 2, env: str = "synthetic",
                    seed: int = 0, base_len: int = 20, image_size: int | None = None) -> Path:
    """Random-walk states; the action is a smooth function of the current state (learnable)."""
    rng = np.random.default_rng(seed)
    with EpisodeWriter(path, attrs={"env": env, "fps": 10}) as w:
        for e in range(episodes):
            length = base_len + 3 * e
            s = np.cumsum(rng.normal(scale=0.3, size=(length, state_dim)), axis=0).astype(np.float32)
            a = np.tanh(s[:, :action_dim]).astype(np.float32)
            data = {"state": s, "action": a}
            if image_size:
                data["img"] = rng.integers(0, 256, size=(length, image_size, image_size, 3), dtype=np.uint8)
            w.add_episode(data, info={"seed": e, "expert": "synthetic"})
    return path


@pytest.fixture(scope="session")
def synthetic_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic(tmp_path_factory.mktemp("data") / "synthetic")


@pytest.fixture(scope="session")
def pusht_like_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Push-T shaped data (18-dim state, 2-dim actions in pixels) for checkpoints the real env can run."""
    path = tmp_path_factory.mktemp("data") / "pusht_like"
    rng = np.random.default_rng(1)
    with EpisodeWriter(path, attrs={"env": "pusht", "fps": 10}) as w:
        for e in range(4):
            length = 30
            s = rng.uniform(50, 450, size=(length, 18)).astype(np.float32)
            a = np.clip(s[:, 16:18] + rng.normal(scale=5, size=(length, 2)), 0, 512).astype(np.float32)
            w.add_episode({"state": s, "action": a}, info={"seed": e})
    return path
