"""Synthetic labelled frames for the VLM tests: six classes, one strong colour each."""

from __future__ import annotations

import numpy as np

CLASSES = ["I", "N", "G", "S", "C", "E"]
MAPPING = {c: "10:euler:ode:none" for c in CLASSES}
# One strong colour per class: a randomly initialised vision tower still separates them.
COLOURS = np.array([[230, 30, 30], [30, 230, 30], [30, 30, 230], [230, 230, 30], [30, 230, 230], [230, 30, 230]])


def frames(n: int, seed: int = 0, size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """n frames whose class (i mod 6) is their colour, with pixel noise."""
    rng = np.random.default_rng(seed)
    labels = np.arange(n) % len(CLASSES)
    noise = rng.normal(0, 20, (n, size, size, 3))
    images = np.clip(COLOURS[labels][:, None, None, :] + noise, 0, 255).astype(np.uint8)
    return images, labels
