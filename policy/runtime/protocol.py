"""The structural Classifier protocol the runtime talks to, and a classifier as a rollout run names it.

`policy` never imports `classifiers`: the app loads an artifact (`classifiers.load_artifact`) and hands the
object in here together with the manifest's mapping dict. Anything with `classes` and `predict(images)` works
(a CNN, a ResNet-18, a few-shot or LoRA VLM, or a test double of your own).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from policy.runtime.config import ClassifierInfo
from policy.runtime.errors import RuntimeConfigError


@runtime_checkable
class Classifier(Protocol):
    classes: list[str]

    def predict(self, images: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        """RGB uint8 images (B, H, W, 3) -> (B, len(classes)) label probabilities."""
        ...


@dataclass
class ClassifierSpec:
    """One classifier of a run: its display name, the loaded object and its label -> triple mapping."""

    name: str
    classifier: Any
    mapping: Mapping[str, str]
    source: str = ""  # where it came from (artifact path), stored in the results
    kind: str = ""  # artifact kind (cnn, resnet18, ...), stored in the results
    info: dict[str, Any] = field(default_factory=dict)  # anything else worth keeping (mapping_version ...)
    env: str = ""  # the task whose frames it learned from ("" unknown): a run on another task is refused

    def to_info(self) -> ClassifierInfo:
        """This classifier as plain data (the configuration checks its mapping); a classifier without
        `classes` and `predict` is refused here."""
        where = f"classifier {self.name!r}"
        if not isinstance(self.classifier, Classifier):
            raise RuntimeConfigError(f"{where}: needs 'classes' and 'predict(images)'")
        classes = list(self.classifier.classes)
        if not classes or not all(isinstance(c, str) for c in classes):
            raise RuntimeConfigError(f"{where}: 'classes' must be a non-empty list of label strings")
        return ClassifierInfo(self.name, tuple(classes), dict(self.mapping), env=self.env, source=self.source)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "source": self.source, "kind": self.kind, "env": self.env,
                "classes": list(self.classifier.classes), "mapping": dict(self.mapping), **self.info}
