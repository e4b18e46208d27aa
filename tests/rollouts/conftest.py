"""Fixtures of the rollout-job tests: the job stack of tests/jobs on SQLite, a tiny random Push-T policy imported
into the policy registry and a tiny CNN artifact (a few epochs on real Push-T frames) in the artifact registry."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from app.core.config import Settings
from app.core.db import Database
from tests.app.jobs.conftest import (  # noqa: F401
    _databases,
    app,
    db,
    researcher,
    settings,
    toy_store,
    wait_finished,
    worker,
)

# Rollout episodes are cut short: enough control steps for every mode to call the policy and the classifier.
MAX_STEPS = 16


@pytest.fixture
def backend() -> str:
    return "sqlite"  # the job stack itself is tested on both backends in tests/jobs


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.policy.runtime.conftest import tiny_policy

    path = tmp_path_factory.mktemp("ckpt") / "pusht_tiny"
    tiny_policy().save_pretrained(path)
    return path


@pytest.fixture(scope="session")
def tiny_cnn(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import numpy as np

    from classifiers.training import LabelledFrames, train_classifier
    from tests.policy.runtime.conftest import CLASSES, MAPPING, expert_frames

    images, labels = expert_frames(episodes=2, every=3)
    split = np.random.default_rng(0).choice(["train", "val", "test"], size=len(labels), p=[0.7, 0.15, 0.15])
    out = tmp_path_factory.mktemp("artifacts") / "cnn"
    return train_classifier(LabelledFrames(images, labels, split, CLASSES, MAPPING),
                            out, kind="cnn", seed=0, epochs=2, patience=2,
                            latency_runs=2, device="cpu")


@pytest.fixture
def policy_id(settings: Settings, tiny_ckpt: Path) -> str:  # noqa: F811
    from app.services.policies import import_policy

    return import_policy(settings, tiny_ckpt, "tiny push-t")


@pytest.fixture
def artifact_id(db: Database, settings: Settings, tiny_cnn: Path) -> str:  # noqa: F811
    """The CNN copied into the registry (folder + row), as a finished train-cnn job would leave it."""
    from app.models import Artifact
    from app.services.artifacts import new_artifact_id, summarize_metrics
    from classifiers.artifact import read_manifest

    art_id = new_artifact_id()
    dest = settings.artifacts_dir / art_id
    settings.artifacts_dir.mkdir(parents=True, exist_ok=True)
    shutil.copytree(tiny_cnn, dest)
    manifest = read_manifest(dest)
    with db.write() as session:
        session.add(Artifact(id=art_id, kind=manifest.kind, name="tiny cnn", path=f"artifacts/{art_id}",
                             classes=list(manifest.classes), metrics=summarize_metrics(manifest.metrics),
                             mapping_version=manifest.mapping_version))
    return art_id
