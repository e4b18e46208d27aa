"""A committee (query by committee): members trained on bootstrap samples beside the artifact's own network, stored
in the artifact, loaded together, and their disagreement per frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from classifiers.artifact import ArtifactError, load_artifact, read_manifest
from classifiers.cnn import load_committee
from classifiers.training import LabelledFrames, TrainingError, train_classifier
from classifiers.training.committee import bootstrap
from classifiers.uncertainty import disagreement
from tests.support.classifiers import CLASSES, MAPPING, shapes, splits

FAST = {"augment": False, "latency_runs": 3, "image_size": 16, "epochs": 3, "patience": 5}


def test_disagreement_is_zero_when_members_agree_and_log_m_at_most() -> None:
    same = np.array([[[0.7, 0.2, 0.1], [0.5, 0.5, 0.0]]] * 3)
    assert disagreement(same) == pytest.approx([0.0, 0.0])
    apart = np.eye(3)[:, None, :]  # three members, one image, each sure of another class
    assert disagreement(apart) == pytest.approx([np.log(3)])
    graded = disagreement(np.array([[[0.9, 0.1]], [[0.6, 0.4]]]))[0]
    # mean KL to the mean, by hand
    mean = np.array([0.75, 0.25])
    by_hand = np.mean([sum(p * np.log(p / mean)) for p in (np.array([0.9, 0.1]), np.array([0.6, 0.4]))])
    assert graded == pytest.approx(by_hand) and 0 < graded < disagreement(apart)[0]
    with pytest.raises(ValueError, match="members >= 2"):
        disagreement(np.ones((1, 2, 3)) / 3)


def test_bootstrap_draws_with_replacement_reproducibly() -> None:
    train = np.arange(10, 60)
    a, b = bootstrap(train, 0, 1), bootstrap(train, 0, 2)
    assert len(a) == len(train) and set(a) <= set(train) and len(set(a)) < len(train)
    assert np.array_equal(a, bootstrap(train, 0, 1)) and not np.array_equal(a, b)


def test_a_committee_is_trained_stored_and_loaded_beside_the_network(tmp_path: Path) -> None:
    images, labels = shapes(160, seed=7)
    data = LabelledFrames(images, labels, splits(160), CLASSES, MAPPING)
    progress: list[tuple[float, str]] = []
    out = train_classifier(data, tmp_path / "committee", committee=3, progress=lambda f, m: progress.append((f, m)),
                           **FAST)
    m = read_manifest(out)
    assert m.params["committee"]["members"] == 3 and m.params["committee"]["seeds"] == [0, 1, 2]
    assert m.params["committee"]["files"] == ["committee/member-1.safetensors", "committee/member-2.safetensors"]
    assert set(m.params["committee"]["files"]) <= set(m.files)  # hashed like every other file
    assert len(m.metrics["committee"]["test_accuracy"]) == 3
    assert m.metrics["committee"]["test_accuracy"][0] == m.metrics["test"]["accuracy"]
    fractions = [f for f, _ in progress]
    assert fractions == sorted(fractions) and any(msg.startswith("[committee member 3 of 3] epoch") for _, msg in progress)

    members = load_committee(out)
    assert len(members) == 3
    probs = np.stack([c.predict(images[:20]) for c in members])
    # the first member is the artifact's own network; the others were trained apart and answer differently
    assert np.allclose(probs[0], load_artifact(out).predict(images[:20]))
    assert not np.allclose(probs[0], probs[1]) and not np.allclose(probs[1], probs[2])
    assert (disagreement(probs) > 0).all()

    alone = train_classifier(data, tmp_path / "alone", **FAST)
    assert "committee" not in read_manifest(alone).params
    with pytest.raises(ArtifactError, match="without a committee"):
        load_committee(alone)
    with pytest.raises(TrainingError, match="params.committee"):
        train_classifier(data, tmp_path / "bad", committee=0, **FAST)
