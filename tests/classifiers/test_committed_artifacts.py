"""The committed CNN artifacts (checkpoints/<task>_cnn, made by bench/classifier_study.py --export) load the way
bench/dasip.py loads them and carry what the runtime needs: the paper's mapping, and held-out metrics that
beat the majority baseline and tell the phases apart (checkpoints/README.md has the numbers)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from classifiers.artifact import load_artifact, read_manifest

ROOT = Path(__file__).resolve().parents[2]
# the paper's table (policy.triple.PAPER_MAPPING), written out: classifiers tests do not import policy
PAPER = {"I": "1:euler:ode:none", "N": "5:euler:ode:none", "G": "10:euler:ode:none", "C": "100:heun:sde:tweedie",
         "E": "1:euler:ode:none"}
TASKS = {"pusht": (96, ["I", "N", "C", "E"]), "lift": (84, ["I", "N", "G", "E"])}  # runtime frame size


@pytest.mark.parametrize("task", sorted(TASKS))
def test_committed_artifact_loads_and_tells_the_phases_apart(task: str) -> None:
    folder = ROOT / "checkpoints" / f"{task}_cnn"
    size, classes = TASKS[task]
    m = read_manifest(folder)  # every file's sha256 checked
    clf = load_artifact(folder)
    assert clf.classes == classes and m.kind == "cnn"
    assert dict(clf.mapping) == {c: PAPER[c] for c in classes}
    test, base = m.metrics["test"], m.metrics["baseline"]
    # it tells the phases apart (the majority answer's balanced accuracy is 1 / n_classes) ...
    assert test["balanced_accuracy"] > base["balanced_accuracy"] + 0.3
    # ... and is more often right than always answering the commonest phase (Push-T: 82 % of frames are C, so
    # the margin there is smaller; tests/policy/runtime/test_committed_classifier.py checks it on fresh episodes)
    assert test["accuracy"] > base["accuracy"] + (0.3 if task == "lift" else 0.05)
    # a frame as the runtime renders it gives one distribution over the classes
    probs = clf.predict(np.full((2, size, size, 3), 255, np.uint8))
    assert probs.shape == (2, len(classes)) and np.allclose(probs.sum(1), 1, atol=1e-5)
    # the stored test predictions cover the whole held-out split the metrics were computed on
    stored = json.loads((folder / "predictions.json").read_text())
    assert len(stored["probs"]) == m.metrics["test"]["n"]
