"""Evaluation of a difficulty classifier: accuracy, per-class scores, confusion matrix, the
majority-class baseline, latency per frame, and the two studies of the paper's appendix
(data efficiency, noise robustness), as plain JSON-able dicts stored in the artifact manifest."""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

PAPER_TRAIN_SIZES: tuple[int, ...] = (100, 200, 300, 500, 2000)
PAPER_NOISE_SIGMAS: tuple[float, ...] = (0.0, 0.05, 0.15, 0.30, 2.0)
NOISE_NAMES = {0.0: "Clean", 0.05: "Low Noise", 0.15: "Medium Noise", 0.30: "High Noise", 2.0: "Extreme Noise"}


def confusion_matrix(y_true: np.ndarray, y_pred: np.ndarray, n_classes: int) -> np.ndarray:
    """Rows: given label, columns: predicted label."""
    cm = np.zeros((n_classes, n_classes), dtype=np.int64)
    np.add.at(cm, (np.asarray(y_true, dtype=np.int64), np.asarray(y_pred, dtype=np.int64)), 1)
    return cm


def _ratio(a: float, b: float) -> float:
    return float(a / b) if b else 0.0


def per_class(cm: np.ndarray, classes: Sequence[str]) -> dict[str, dict[str, float | int]]:
    out: dict[str, dict[str, float | int]] = {}
    for i, label in enumerate(classes):
        tp = int(cm[i, i])
        precision = _ratio(tp, cm[:, i].sum())
        recall = _ratio(tp, cm[i, :].sum())
        f1 = _ratio(2 * precision * recall, precision + recall)
        out[label] = {"precision": round(precision, 6), "recall": round(recall, 6), "f1": round(f1, 6),
                      "support": int(cm[i, :].sum()), "predicted": int(cm[:, i].sum())}
    return out


def evaluate(probs: np.ndarray, y_true: np.ndarray, classes: Sequence[str]) -> dict[str, Any]:
    """Scores of (N, C) probabilities against given labels (class indices)."""
    y_true = np.asarray(y_true, dtype=np.int64)
    n = len(y_true)
    if n == 0:
        return {"n": 0, "accuracy": None, "macro_f1": None, "per_class": {}, "confusion_matrix": None}
    y_pred = np.asarray(probs).argmax(axis=1)
    cm = confusion_matrix(y_true, y_pred, len(classes))
    scores = per_class(cm, classes)
    # macro scores over the classes that occur in this split: an absent class has no recall to average
    present = [s for s in scores.values() if s["support"]]
    return {
        "n": int(n),
        "accuracy": round(float((y_pred == y_true).mean()), 6),
        "balanced_accuracy": round(float(np.mean([s["recall"] for s in present])), 6) if present else 0.0,
        "macro_f1": round(float(np.mean([s["f1"] for s in present])), 6) if present else 0.0,
        "per_class": scores,
        "confusion_matrix": {"labels": list(classes), "rows": "given", "columns": "predicted",
                             "matrix": cm.tolist()},
    }


def majority_baseline(train_labels: np.ndarray, test_labels: np.ndarray, classes: Sequence[str]) -> dict[str, Any]:
    """Always answer the most common label of the training split (ties: the first in class order)."""
    counts = np.bincount(np.asarray(train_labels, dtype=np.int64), minlength=len(classes))
    majority = int(counts.argmax())
    test_labels = np.asarray(test_labels, dtype=np.int64)
    if not len(test_labels):
        return {"label": classes[majority], "accuracy": None, "balanced_accuracy": None}
    scores = evaluate(np.eye(len(classes))[np.full(len(test_labels), majority)], test_labels, classes)
    return {"label": classes[majority], "accuracy": scores["accuracy"],
            "balanced_accuracy": scores["balanced_accuracy"], "macro_f1": scores["macro_f1"]}


def measure_latency(predict: Callable[[np.ndarray], Any], images: np.ndarray | Sequence[np.ndarray],
                    runs: int = 200, warmup: int = 10, threads: int = 1) -> dict[str, Any]:
    """Wall time of ``predict`` on one frame at a time (batch 1, preprocessing included) with
    ``threads`` torch threads; the previous thread count is restored."""
    import torch

    if len(images) == 0 or runs < 1:
        return {"median_ms": None, "p95_ms": None, "runs": 0, "threads": threads, "batch": 1}
    frames = [np.asarray(images[i])[None] for i in range(min(len(images), 64))]
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for i in range(warmup):
            predict(frames[i % len(frames)])
        times = []
        for i in range(runs):
            t0 = time.perf_counter()
            predict(frames[i % len(frames)])
            times.append((time.perf_counter() - t0) * 1000.0)
    finally:
        torch.set_num_threads(before)
    times.sort()
    p95 = times[min(len(times) - 1, int(np.ceil(0.95 * len(times))) - 1)]
    return {"median_ms": round(statistics.median(times), 4), "p95_ms": round(p95, 4), "runs": runs,
            "threads": threads, "batch": 1, "includes_preprocessing": True,
            "input_shape": list(frames[0].shape[1:])}


def plot_confusion(matrix: Sequence[Sequence[int]], classes: Sequence[str], path: str | os.PathLike[str],
                   title: str = "Confusion matrix (test split)") -> Path:
    """PNG of a confusion matrix, rows normalised for the colour, counts written in the cells."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cm = np.asarray(matrix, dtype=np.float64)
    rows = cm.sum(axis=1, keepdims=True)
    frac = np.divide(cm, rows, out=np.zeros_like(cm), where=rows > 0)
    n = len(classes)
    fig = Figure(figsize=(1.0 + 0.6 * n, 0.8 + 0.6 * n), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    im = ax.imshow(frac, cmap="Blues", vmin=0.0, vmax=1.0)
    ax.set_xticks(range(n), labels=list(classes))
    ax.set_yticks(range(n), labels=list(classes))
    ax.set_xlabel("predicted")
    ax.set_ylabel("given label")
    ax.set_title(title, fontsize=9)
    for i in range(n):
        for j in range(n):
            ax.text(j, i, str(int(cm[i, j])), ha="center", va="center", fontsize=8,
                    color="white" if frac[i, j] > 0.5 else "black")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(str(path), format="png")
    return path


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def data_efficiency_markdown(rows: Sequence[dict[str, Any]], name: str = "this task") -> str:
    """The study as a row of the paper's table "CNN accuracy with varying training data sizes"."""
    sizes = [r["train_images"] for r in rows]
    head = "| Environment | " + " | ".join(str(s) for s in sizes) + " | Test Set Size |"
    sep = "|---|" + "---|" * len(sizes) + "---|"
    test = rows[0].get("test_size", "-") if rows else "-"
    body = f"| {name} | " + " | ".join(_pct(r.get("accuracy")) for r in rows) + f" | {test} |"
    return "\n".join([head, sep, body])


def noise_markdown(rows: Sequence[dict[str, Any]], name: str = "this task") -> str:
    """The study as a row of the paper's table "CNN accuracy (%) under different noise levels"."""
    head = "| Environment | " + " | ".join(
        f"{NOISE_NAMES.get(r['sigma'], 'Noise')} (sigma={r['sigma']})" for r in rows) + " |"
    sep = "|---|" + "---|" * len(rows) + ""
    cells = []
    for r in rows:
        acc = r.get("accuracy")
        cell = "-" if acc is None else f"{100 * acc:.2f}"
        if r["sigma"] != 0 and r.get("delta") is not None:
            cell += f" ({100 * r['delta']:+.2f})"
        cells.append(cell)
    return "\n".join([head, sep, f"| {name} | " + " | ".join(cells) + " |"])
