"""Fixtures for the runtime tests: the tiny random Push-T policy (tests/conftest.py writes it) read back, and a
tiny CNN artifact trained for a few epochs on real Push-T frames (scripted expert, oracle phases as labels)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.support.runtime import CLASSES, MAPPING, expert_frames


@pytest.fixture(scope="session")
def ckpt(tiny_ckpt: Path) -> Path:
    """A random tiny policy written and read back through the real checkpoint code."""
    return tiny_ckpt


@pytest.fixture(scope="session")
def policy(ckpt: Path):
    from policy.modeling_sip import SIPPolicy

    return SIPPolicy.from_pretrained(ckpt)


@pytest.fixture(scope="session")
def cnn_artifact(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from classifiers.training import LabelledFrames, train_classifier

    images, labels = expert_frames()
    rng = np.random.default_rng(0)
    split = rng.choice(["train", "val", "test"], size=len(labels), p=[0.7, 0.15, 0.15])
    out = tmp_path_factory.mktemp("artifacts") / "cnn"
    return train_classifier(LabelledFrames(images, labels, split, CLASSES, MAPPING),
                            out, kind="cnn", seed=0, epochs=3, patience=3,
                            latency_runs=3, device="cpu")


@pytest.fixture(scope="session")
def cnn_spec(cnn_artifact: Path):
    from classifiers.artifact import load_artifact, read_manifest
    from policy.runtime import ClassifierSpec

    manifest = read_manifest(cnn_artifact)
    return ClassifierSpec("cnn", load_artifact(cnn_artifact), manifest.mapping, source=str(cnn_artifact),
                          kind=manifest.kind)
