"""Evaluation fields: scores, baseline, latency, plots, the two studies."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from classifiers.artifact import read_manifest
from classifiers.evaluation import (
    PAPER_NOISE_SIGMAS,
    confusion_matrix,
    data_efficiency_markdown,
    evaluate,
    majority_baseline,
    measure_latency,
    noise_markdown,
    plot_confusion,
)
from tests.support.classifiers import CLASSES


def test_scores_on_a_hand_checked_example() -> None:
    y_true = np.array([0, 0, 0, 1, 1, 2])
    y_pred = np.array([0, 0, 1, 1, 2, 2])
    probs = np.eye(3)[y_pred]
    assert confusion_matrix(y_true, y_pred, 3).tolist() == [[2, 1, 0], [0, 1, 1], [0, 0, 1]]
    r = evaluate(probs, y_true, ["a", "b", "c"])
    assert r["n"] == 6 and r["accuracy"] == pytest.approx(4 / 6, abs=1e-6)
    assert r["per_class"]["a"] == {"precision": 1.0, "recall": pytest.approx(2 / 3, abs=1e-6),
                                   "f1": pytest.approx(0.8, abs=1e-6), "support": 3, "predicted": 2}
    assert r["per_class"]["b"]["precision"] == 0.5 and r["per_class"]["c"]["recall"] == 1.0
    assert r["confusion_matrix"]["rows"] == "given"
    assert r["balanced_accuracy"] == pytest.approx((2 / 3 + 1 / 2 + 1) / 3, abs=1e-6)
    base = majority_baseline(np.array([2, 2, 1]), y_true, ["a", "b", "c"])
    assert base["label"] == "c" and base["accuracy"] == pytest.approx(1 / 6, abs=1e-6)
    assert base["balanced_accuracy"] == pytest.approx(1 / 3, abs=1e-6)
    assert evaluate(np.zeros((0, 3)), np.zeros(0), ["a", "b", "c"])["accuracy"] is None


def test_manifest_carries_the_evaluation(trained: Path) -> None:
    m = read_manifest(trained)
    test = m.metrics["test"]
    assert set(test["per_class"]) == set(CLASSES)
    assert sum(v["support"] for v in test["per_class"].values()) == test["n"]
    cm = np.asarray(test["confusion_matrix"]["matrix"])
    assert cm.shape == (4, 4) and cm.sum() == test["n"] and np.trace(cm) / cm.sum() == pytest.approx(test["accuracy"])
    assert json.loads((trained / "confusion_matrix.json").read_text())["matrix"] == cm.tolist()
    assert (trained / "confusion_matrix.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lat = m.metrics["latency"]
    assert lat["threads"] == 1 and lat["batch"] == 1 and lat["runs"] == 30 and lat["includes_preprocessing"]
    assert 0 < lat["median_ms"] <= lat["p95_ms"] < 1000
    assert lat["input_shape"] == [16, 16, 3]
    tr = m.metrics["training"]
    assert 1 <= tr["best_epoch"] <= tr["epochs_run"] <= 6 and tr["device"] == "cpu"
    hist = json.loads((trained / "history.json").read_text())["history"]
    assert len(hist) == tr["epochs_run"] and all(h["val_loss"] is not None for h in hist)
    assert m.preprocessing["image_size"] == 32 and m.preprocessing["equalize"] is True
    assert len(m.preprocessing["mean"]) == 3 and min(m.preprocessing["std"]) > 0
    assert m.created_at and m.code_version


def test_data_efficiency_study_is_shaped_like_the_paper_table(trained: Path) -> None:
    study = read_manifest(trained).metrics["data_efficiency"]
    rows = study["rows"]
    assert [r["train_images"] for r in rows] == [40, 80, 1000]
    assert all(0.0 <= r["accuracy"] <= 1.0 and r["test_size"] == 96 for r in rows[:2])
    assert rows[2]["accuracy"] is None and rows[2]["skipped"] == "only 312 training images"
    table = data_efficiency_markdown(rows, "synthetic")
    assert table.splitlines()[0] == "| Environment | 40 | 80 | 1000 | Test Set Size |"
    assert table.splitlines()[2].startswith("| synthetic | ") and table.endswith("| - | 96 |")


def test_noise_study_is_shaped_like_the_paper_table(trained: Path) -> None:
    m = read_manifest(trained)
    study = m.metrics["noise_robustness"]
    rows = study["rows"]
    assert [r["sigma"] for r in rows] == list(PAPER_NOISE_SIGMAS) and study["seed"] == 42
    assert rows[0]["accuracy"] == pytest.approx(m.metrics["test"]["accuracy"]) and rows[0]["delta"] == 0
    assert all(r["delta"] == pytest.approx(r["accuracy"] - rows[0]["accuracy"], abs=1e-6) for r in rows)
    # sigma 2 on [0, 1] images is nearly salt-and-pepper: it must hurt
    assert rows[-1]["accuracy"] < rows[0]["accuracy"]
    table = noise_markdown(rows, "synthetic")
    assert "Extreme Noise (sigma=2.0)" in table.splitlines()[0]


def test_latency_measures_one_frame_at_a_time() -> None:
    import torch

    shapes_seen = []
    lat = measure_latency(lambda x: shapes_seen.append(x.shape), np.zeros((3, 8, 8, 3), np.uint8), runs=20, warmup=2)
    assert set(shapes_seen) == {(1, 8, 8, 3)} and len(shapes_seen) == 22
    assert lat["runs"] == 20 and lat["median_ms"] <= lat["p95_ms"]
    assert torch.get_num_threads() == 1 or lat["threads"] == 1


def test_confusion_plot_writes_a_png(tmp_path: Path) -> None:
    p = plot_confusion([[3, 1], [0, 0]], ["a", "b"], tmp_path / "cm.png")
    assert p.read_bytes()[:4] == b"\x89PNG"
