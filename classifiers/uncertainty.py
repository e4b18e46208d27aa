"""How sure a classifier is of each image: the top label, its probability, the margin to the runner-up, and how
much a committee of classifiers disagrees on it.

Used by the studio's machine suggestions and its active-learning queue (least confident, smallest margin or most
disputed first). Plain numpy over ``Classifier.predict`` output, so any artifact kind works.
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


def disagreement(member_probs: np.ndarray) -> np.ndarray:
    """(M, B, C) probabilities of M committee members -> (B,) disagreement: the mean KL divergence of each
    member's distribution from the committee's mean (in nats; 0 when all members agree, at most log M). Unlike
    the vote entropy of M hard votes it stays graded with a committee of 3 and sees members that share a top
    label but not their confidence."""
    p = np.asarray(member_probs, dtype=np.float64)
    if p.ndim != 3 or p.shape[0] < 2:
        raise ValueError(f"committee probabilities must be (members >= 2, images, classes), got shape {p.shape}")
    p = np.clip(p, 0.0, None)
    p = p / np.maximum(p.sum(axis=2, keepdims=True), 1e-12)
    mean = p.mean(axis=0)
    # 0 log 0 = 0: a class a member gives no mass adds nothing to its divergence
    ratio = np.where(p > 0, p / np.maximum(mean[None], 1e-300), 1.0)
    return np.maximum((p * np.log(ratio)).sum(axis=2).mean(axis=0), 0.0)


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
