"""Fixtures of the VLM tests: one tiny random Qwen2.5-VL built offline per session, synthetic labelled frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

CLASSES = ["I", "N", "G", "S", "C", "E"]
MAPPING = {c: "10:euler:ode:none" for c in CLASSES}
# One strong colour per class: a randomly initialised vision tower still separates them.
COLOURS = np.array([[230, 30, 30], [30, 230, 30], [30, 30, 230], [230, 230, 30], [30, 230, 230], [230, 30, 230]])


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from classifiers.vlm.tiny import build_tiny_qwen25vl

    return build_tiny_qwen25vl(tmp_path_factory.mktemp("vlm") / "tiny-qwen25vl")


def frames(n: int, seed: int = 0, size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """n frames whose class (i mod 6) is their colour, with pixel noise."""
    rng = np.random.default_rng(seed)
    labels = np.arange(n) % len(CLASSES)
    noise = rng.normal(0, 20, (n, size, size, 3))
    images = np.clip(COLOURS[labels][:, None, None, :] + noise, 0, 255).astype(np.uint8)
    return images, labels


@pytest.fixture(scope="session")
def tiny_vlm(tiny_model: Path):
    from classifiers.vlm.loading import load_vlm

    return load_vlm(tiny_model)
