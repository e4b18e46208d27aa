"""Evaluation of a VLM classifier on labelled frames, in the same form as the CNN's artifacts.

Scores come from ``classifiers.evaluation.evaluate`` (accuracy, macro F1, per class, confusion matrix) and the
latency dict has the keys of ``classifiers.evaluation.measure_latency``; a VLM is too slow for 200 timing runs,
so the latency is measured on the evaluation pass itself (every held-out frame once, batch 1).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from classifiers.evaluation import evaluate as score_probs
from classifiers.evaluation import majority_baseline, plot_confusion
from classifiers.vlm.errors import Cancelled, VLMError
from classifiers.vlm.prompt import hard_labels

__all__ = ["evaluate_frames", "held_out_mask", "majority_baseline", "score_probs", "write_confusion"]


def held_out_mask(split: Sequence[str] | np.ndarray | None, n: int) -> tuple[np.ndarray, str]:
    """Frames of the held-out split: "test" when there is one, else "val"; (mask, name or "none")."""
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


def evaluate_frames(
    classifier: Any,
    images: Sequence[np.ndarray] | np.ndarray,
    targets: np.ndarray,
    classes: Sequence[str] | None = None,
    progress: Callable[[float, str], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> tuple[dict[str, Any], np.ndarray, dict[str, Any]]:
    """Classify each frame alone (batch 1, as the runtime does): (scores, probs (N, C), latency).

    ``should_stop()`` is checked before every frame (raises Cancelled); ``progress(fraction, message)`` after.
    """
    import torch

    classes = list(classes or classifier.classes)
    true, _ = hard_labels(targets, len(classes))
    if len(images) != len(true):
        raise VLMError(f"evaluate: {len(images)} images but {len(true)} targets")
    probs = np.zeros((len(true), len(classes)), dtype=np.float32)
    times: list[float] = []
    for i, img in enumerate(images):
        if should_stop is not None and should_stop():
            raise Cancelled("evaluation cancelled")
        t0 = time.perf_counter()
        probs[i] = classifier.predict([img])[0]
        times.append((time.perf_counter() - t0) * 1000.0)
        if progress is not None:
            progress((i + 1) / len(true), f"evaluated {i + 1}/{len(true)} frames")
    return score_probs(probs, true, classes), probs, latency_summary(times, torch.get_num_threads())


def latency_summary(times_ms: Sequence[float], threads: int) -> dict[str, Any]:
    if not times_ms:
        return {"median_ms": None, "p95_ms": None, "mean_ms": None, "runs": 0, "threads": threads, "batch": 1}
    t = np.sort(np.asarray(times_ms))
    p95 = float(t[min(len(t) - 1, int(np.ceil(0.95 * len(t))) - 1)])
    return {"median_ms": round(float(np.median(t)), 3), "p95_ms": round(p95, 3),
            "mean_ms": round(float(t.mean()), 3), "runs": int(len(t)), "threads": threads, "batch": 1,
            "includes_preprocessing": True, "measured_on": "the evaluation pass (each frame once)"}


def write_confusion(folder: Path, scores: dict[str, Any], classes: Sequence[str], title: str) -> None:
    """confusion_matrix.json and .png in an artifact folder, as the CNN's artifacts have them."""
    import json

    cm = scores.get("confusion_matrix")
    if cm is None:
        return
    (folder / "confusion_matrix.json").write_text(json.dumps(cm, indent=1) + "\n")
    plot_confusion(cm["matrix"], classes, folder / "confusion_matrix.png", title=title)
