"""How sure a classifier is of each image: the top label, its probability, the margin to the runner-up.

Used by the studio's machine suggestions and its active-learning queue (least confident or smallest margin
first). Plain numpy over ``Classifier.predict`` output, so any artifact kind works.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

MEASURES = ("uncertainty", "margin")


@dataclass(frozen=True)
class Scored:
    label: str
    confidence: float  # top probability
    margin: float  # top minus second probability (the top probability for a single class)
    probs: dict[str, float]

    def uncertainty(self, measure: str) -> float:
        """High first in an active-learning order: 1 - confidence ("uncertainty") or 1 - margin ("margin")."""
        if measure == "margin":
            return 1.0 - self.margin
        if measure == "uncertainty":
            return 1.0 - self.confidence
        raise ValueError(f"measure: {measure!r} is not one of {', '.join(MEASURES)}")


def score(probs: np.ndarray, classes: Sequence[str]) -> list[Scored]:
    """(B, C) probabilities in `classes` order -> one Scored per row."""
    p = np.asarray(probs, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != len(classes):
        raise ValueError(f"probabilities of shape {p.shape} do not match {len(classes)} classes")
    order = np.argsort(-p, axis=1)
    out = []
    for row, idx in zip(p, order, strict=True):
        top = float(row[idx[0]])
        second = float(row[idx[1]]) if len(idx) > 1 else 0.0
        out.append(Scored(label=str(classes[idx[0]]), confidence=round(top, 6), margin=round(top - second, 6),
                          probs={str(c): round(float(v), 6) for c, v in zip(classes, row, strict=True)}))
    return out


def predict_in_batches(predict: Callable[[list[np.ndarray]], np.ndarray], images: Iterable[np.ndarray],
                       batch: int = 256, on_batch: Callable[[int], None] | None = None) -> np.ndarray:
    """`predict` over an iterable of images, `batch` at a time (memory stays bounded on big projects);
    `on_batch(done)` after each batch (progress, a stop check)."""
    chunks: list[np.ndarray] = []
    pending: list[np.ndarray] = []
    done = 0
    for image in images:
        pending.append(image)
        if len(pending) == batch:
            chunks.append(np.asarray(predict(pending)))
            done += len(pending)
            pending = []
            if on_batch is not None:
                on_batch(done)
    if pending:
        chunks.append(np.asarray(predict(pending)))
        done += len(pending)
        if on_batch is not None:
            on_batch(done)
    return np.concatenate(chunks) if chunks else np.zeros((0, 0))
