"""Evaluation of a VLM classifier on labelled frames: accuracy, per class, confusion, latency per frame.

The same numbers the CNN's artifacts carry, so the pages can show every kind side by side.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from classifiers.vlm.errors import Cancelled, VLMError
from classifiers.vlm.prompt import hard_labels


def held_out_mask(split: Sequence[str] | np.ndarray | None, n: int) -> tuple[np.ndarray, str]:
    """Frames of the held-out split: "test" when there is one, else "val"; (mask, name)."""
    if split is None:
        return np.zeros(n, dtype=bool), "none"
    s = np.asarray(split).astype(str)
    if s.shape != (n,):
        raise VLMError(f"split: expected {n} values of 'train'/'val'/'test', got shape {s.shape}")
    bad = sorted(set(s.tolist()) - {"train", "val", "test"})
    if bad:
        raise VLMError(f"split: values must be 'train', 'val' or 'test', got {bad}")
    for name in ("test", "val"):
        if (s == name).any():
            return s == name, name
    return np.zeros(n, dtype=bool), "none"


def classification_metrics(true: np.ndarray, pred: np.ndarray, classes: Sequence[str]) -> dict[str, Any]:
    c = len(classes)
    confusion = np.zeros((c, c), dtype=np.int64)
    for t, p in zip(true, pred, strict=True):
        confusion[int(t), int(p)] += 1
    per_class: dict[str, dict[str, float | int]] = {}
    for i, label in enumerate(classes):
        tp = int(confusion[i, i])
        support = int(confusion[i].sum())
        predicted = int(confusion[:, i].sum())
        precision = tp / predicted if predicted else 0.0
        recall = tp / support if support else 0.0
        f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        per_class[label] = {"precision": precision, "recall": recall, "f1": f1, "support": support}
    n = int(len(true))
    present = [lab for lab in classes if per_class[lab]["support"]]
    return {
        "n": n,
        "accuracy": float((true == pred).mean()) if n else 0.0,
        "balanced_accuracy": float(np.mean([per_class[lab]["recall"] for lab in present])) if present else 0.0,
        "per_class": per_class,
        "confusion": confusion.tolist(),  # rows: true label, columns: predicted label, in `classes` order
        "classes": list(classes),
    }


def evaluate(
    classifier: Any,
    images: Sequence[np.ndarray] | np.ndarray,
    targets: np.ndarray,
    classes: Sequence[str] | None = None,
    progress: Callable[[float, str], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """Classify each frame alone (batch 1, as the runtime does) and report accuracy, confusion and latency.

    ``should_stop()`` is checked before every frame (raises Cancelled); ``progress(fraction, message)`` after.
    """
    classes = list(classes or classifier.classes)
    true, _ = hard_labels(targets, len(classes))
    if len(images) != len(true):
        raise VLMError(f"evaluate: {len(images)} images but {len(true)} targets")
    preds = np.zeros(len(true), dtype=np.int64)
    latencies: list[float] = []
    for i, img in enumerate(images):
        if should_stop is not None and should_stop():
            raise Cancelled("evaluation cancelled")
        t0 = time.perf_counter()
        probs = classifier.predict([img])
        latencies.append(time.perf_counter() - t0)
        preds[i] = int(np.argmax(probs[0]))
        if progress is not None:
            progress((i + 1) / len(true), f"evaluated {i + 1}/{len(true)} frames")
    metrics = classification_metrics(true, preds, classes)
    lat = np.asarray(latencies) * 1000.0
    metrics["latency_ms_per_frame"] = {
        "mean": float(lat.mean()) if lat.size else 0.0,
        "median": float(np.median(lat)) if lat.size else 0.0,
        "p95": float(np.percentile(lat, 95)) if lat.size else 0.0,
    }
    metrics["predictions"] = preds.tolist()
    return metrics
