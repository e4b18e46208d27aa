"""A committee for query-by-committee active learning: more networks of the same recipe beside the artifact's own.

Member i (1 .. committee - 1) trains with seed ``seed + i`` on a bootstrap sample of the training split (as many
rows, drawn with replacement from a generator seeded by the run's seed and i), early-stopped on the same
validation split, with the run's preprocessing. Different seeds and samples make the members disagree where the
labels leave the answer open, which is what the disagreement queue order asks for. Each member keeps its own
resume state, so a resumed job retrains only the members it had not finished.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from classifiers.cnn import CNNClassifier
from classifiers.evaluation import evaluate
from classifiers.training.fit import FitResult, FitSetting, Report, ShouldStop, fit
from classifiers.training.inputs import CheckedData, take
from classifiers.training.resume import member_checkpoint

MEMBER_DIR = "committee"  # inside the artifact: committee/member-<i>.safetensors
SAMPLE = "bootstrap of the training split"


def member_file(i: int) -> str:
    return f"{MEMBER_DIR}/member-{i}.safetensors"


def bootstrap(train_idx: np.ndarray, seed: int, i: int) -> np.ndarray:
    """Member i's training rows: len(train) draws with replacement, the same for the same run seed and i."""
    rng = np.random.default_rng([seed, i])
    return train_idx[rng.integers(0, len(train_idx), len(train_idx))]


def train_members(setting: FitSetting, data: CheckedData, size: int, ckdir: Path | None,
                  part: Callable[[int, str], Report], first_part: int, should_stop: ShouldStop | None,
                  ) -> list[FitResult]:
    """Fit members 1 .. size - 1; ``part(first_part + i - 1, label)`` reports member i's progress."""
    train_idx, val_idx = data.index["train"], data.index["val"]
    params = setting.params.model_copy(update={"data_efficiency": None, "noise_robustness": None})
    out = []
    for i in range(1, size):
        member = dataclasses.replace(setting, params=params, seed=setting.seed + i)
        out.append(fit(member, bootstrap(train_idx, setting.seed, i), val_idx, member_checkpoint(ckdir, i),
                       part(first_part + i - 1, f"[committee member {i + 1} of {size}] "), should_stop))
    return out


def describe(size: int, seed: int) -> dict[str, Any]:
    """The manifest's ``params.committee``: what the loader needs (the member files) and how they were made."""
    return {"members": size, "seeds": [seed + i for i in range(size)], "sample": SAMPLE,
            "files": [member_file(i) for i in range(1, size)]}


def committee_metrics(main: CNNClassifier, members: list[FitResult], data: CheckedData, classes: list[str],
                      ) -> dict[str, Any]:
    """The manifest's ``metrics.committee``: each member's test accuracy (the artifact's own network first) and
    the epochs each added member ran."""
    test_idx = data.index["test"]
    images = take(data.images, test_idx)
    accuracy = []
    for clf in [main, *(CNNClassifier(r.model, main.preprocessing, classes, device="cpu") for r in members)]:
        probs = clf.predict(images) if len(test_idx) else np.zeros((0, len(classes)), np.float32)
        accuracy.append(evaluate(probs, data.hard[test_idx], classes)["accuracy"])
    return {"members": len(members) + 1, "test_accuracy": accuracy, "epochs_run": [r.epochs_run for r in members]}
