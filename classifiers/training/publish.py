"""Writing a trained CNN / ResNet-18 classifier as an artifact (atomically, through ``write_artifact``).

Besides the manifest and the weights the folder holds ``history.json`` (the epochs of the main fit),
``predictions.json`` (test-split probabilities beside the given labels), the test split's confusion matrix as
JSON and PNG and, for a run with a committee, the added members' weights (``committee/member-<i>.safetensors``,
listed in the manifest's ``params.committee``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from classifiers.artifact import Manifest, write_artifact
from classifiers.cnn import WEIGHTS
from classifiers.cnn import save_weights as _save_weights
from classifiers.evaluation import plot_confusion
from classifiers.training.committee import MEMBER_DIR, describe, member_file
from classifiers.training.fit import FitResult, FitSetting
from classifiers.training.inputs import SPLITS, TrainingRun


def manifest(run: TrainingRun, setting: FitSetting, result: FitResult, metrics: dict[str, Any]) -> Manifest:
    data, p, classes = run.data, run.params, run.classes
    counts = {c: round(float(v), 3)
              for c, v in zip(classes, data.soft[data.index["train"]].sum(axis=0), strict=True)}
    committee = {"committee": describe(p.committee, run.seed)} if p.committee > 1 else {}
    return Manifest(
        kind=run.kind, classes=classes, mapping=dict(run.mapping),
        preprocessing=setting.pre.to_dict(), metrics=metrics, snapshot=dict(run.snapshot),
        params={"model": setting.spec, "train": p.to_dict(), "seed": run.seed,
                "pretrained": result.pretrained,
                "data": {"n": {s: int(len(data.index[s])) for s in SPLITS}, "soft_labels": data.given_soft
                         and p.soft_labels, "train_class_mass": counts},
                "torch": torch.__version__, "fingerprint": setting.fingerprint, **committee},
    )


def write_cnn_artifact(run: TrainingRun, setting: FitSetting, result: FitResult, metrics: dict[str, Any],
                       test_probs: np.ndarray, members: list[FitResult] | None = None) -> Path:
    data, classes = run.data, run.classes
    test_idx = data.index["test"]
    cm = metrics["test"]["confusion_matrix"]
    with write_artifact(run.out, manifest(run, setting, result, metrics), overwrite=run.overwrite) as tmp:
        _save_weights(result.model, tmp / WEIGHTS)
        if members:
            (tmp / MEMBER_DIR).mkdir()
            for i, member in enumerate(members, start=1):
                _save_weights(member.model, tmp / member_file(i))
        _write_json(tmp / "history.json", {"history": result.history, "best_epoch": result.best_epoch})
        _write_json(tmp / "predictions.json", {
            "split": "test", "index": test_idx.tolist(), "classes": classes,
            "given": data.hard[test_idx].tolist(), "probs": test_probs.astype(np.float64).tolist()})
        if cm is not None:
            _write_json(tmp / "confusion_matrix.json", cm)
            plot_confusion(cm["matrix"], classes, tmp / "confusion_matrix.png",
                           title=f"{run.kind} test split: accuracy {metrics['test']['accuracy']:.3f}"
                                 f" (majority {metrics['baseline']['accuracy']:.3f})")
    return run.out


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=1) + "\n")
