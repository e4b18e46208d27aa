"""Fixtures of the classifier tests: synthetic shape frames (tests/support/classifiers.py) and one CNN trained on them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.support.classifiers import CLASSES, MAPPING, shapes, splits


@pytest.fixture(scope="session")
def data() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    images, labels = shapes(480, seed=0)
    return images, labels, splits(len(images))


@pytest.fixture(scope="session")
def training_progress() -> list[tuple[float, str]]:
    """What the shared training run (`trained`) reported, (fraction, message) in order."""
    return []


@pytest.fixture(scope="session")
def trained(tmp_path_factory: pytest.TempPathFactory, data: tuple[np.ndarray, np.ndarray, np.ndarray],
            training_progress: list[tuple[float, str]]) -> Path:
    """One CNN artifact at the paper's 32 px with both studies on, shared by the read-only tests."""
    from classifiers.training import LabelledFrames, train_classifier

    images, labels, split = data
    out = tmp_path_factory.mktemp("artifacts") / "cnn"
    return train_classifier(
        LabelledFrames(images, labels, split, CLASSES, MAPPING),
out, kind="cnn", snapshot={"id": "snap-1", "hash": "abc123"},
        seed=0, epochs=6, patience=4, latency_runs=30, noise_robustness=True, data_efficiency=[40, 80, 1000],
        progress=lambda fraction, message: training_progress.append((fraction, message)),
    )

