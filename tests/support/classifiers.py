"""Synthetic frames whose classes differ by shape (not colour: per-channel equalisation removes colour)."""

from __future__ import annotations

import numpy as np

CLASSES = ["I", "N", "G", "S"]
MAPPING = {"I": "1:euler:ode:none", "N": "5:euler:ode:none", "G": "10:euler:ode:none", "S": "50:euler:sde:euler"}


def shapes(n: int, seed: int, size: int = 16, probs: tuple[float, ...] = (0.4, 0.3, 0.2, 0.1)) -> tuple[np.ndarray, np.ndarray]:
    """Class 0 a horizontal bar, 1 a vertical bar, 2 a filled square, 3 a diagonal; random place,
    random colour, noisy background."""
    rng = np.random.default_rng(seed)
    labels = rng.choice(len(probs), size=n, p=np.asarray(probs) / np.sum(probs))
    images = rng.integers(0, 70, size=(n, size, size, 3)).astype(np.int32)
    for i, k in enumerate(labels):
        colour = rng.integers(120, 186, size=3)
        a, b = rng.integers(1, size - 6, size=2)
        if k == 0:
            images[i, a:a + 2, 1:size - 1] += colour
        elif k == 1:
            images[i, 1:size - 1, b:b + 2] += colour
        elif k == 2:
            images[i, a:a + 5, b:b + 5] += colour
        else:
            d = np.arange(1, size - 1)
            images[i, d, d] += colour
            images[i, d[:-1], d[1:]] += colour
    return np.clip(images, 0, 255).astype(np.uint8), labels.astype(np.int64)


def splits(n: int, val: float = 0.15, test: float = 0.2) -> np.ndarray:
    """train, then val, then test labels for n frames in order."""
    n_test, n_val = int(n * test), int(n * val)
    return np.array(["train"] * (n - n_val - n_test) + ["val"] * n_val + ["test"] * n_test)
