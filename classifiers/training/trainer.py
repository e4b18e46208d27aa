"""``train_classifier``: check, prepare the frames, fit, evaluate, run the studies, publish the artifact."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from classifiers.cnn import DEFAULT_IMAGE_SIZE, CNNClassifier
from classifiers.data import LabelledFrames
from classifiers.errors import Cancelled
from classifiers.evaluation import evaluate, majority_baseline, measure_latency
from classifiers.params import TrainingError, TrainParams
from classifiers.preprocess import ImageError, Preprocessing, channel_stats, prepare
from classifiers.training.augment import noisy_batches
from classifiers.training.committee import committee_metrics, train_members
from classifiers.training.fit import FitResult, FitSetting, Report, ShouldStop, fit
from classifiers.training.inputs import TrainingRun, check_run, fingerprint, take
from classifiers.training.publish import write_cnn_artifact
from classifiers.training.resume import CHECKPOINT, remove_checkpoints
from classifiers.training.studies import data_efficiency, noise_robustness

Progress = Callable[[float, str], None]
Parts = Callable[[int, str], Report]


def train_classifier(
    data: LabelledFrames,
    out: str | os.PathLike[str],
    *,
    kind: str = "cnn",
    snapshot: Mapping[str, Any] | None = None,
    params: Mapping[str, Any] | TrainParams | None = None,
    seed: int = 0,
    progress: Progress | None = None,
    should_stop: ShouldStop | None = None,
    checkpoint_dir: str | os.PathLike[str] | None = None,
    overwrite: bool = False,
    **overrides: Any,
) -> Path:
    """Train a ``cnn`` or ``resnet18`` classifier on ``data`` and write its artifact at ``out``; returns ``out``.

    ``data.split`` is required here: "val" drives early stopping, "test" is held out for the metrics.
    ``params`` (a :class:`TrainParams` or a dict of its fields) and keyword ``overrides`` set the training
    parameters. Deterministic for a seed on CPU; resumes from the state kept in ``checkpoint_dir``.
    """
    run = check_run(data, out, kind, snapshot, params, seed, checkpoint_dir, overwrite, overrides)
    tell = progress or (lambda fraction, message: None)
    setting = _prepare(run)
    part = _progress_parts(run, tell)
    train = run.data.index["train"]
    tell(0.0, f"training {kind} on {len(train)} images ({run.device.type})")
    ckpt = run.ckdir / CHECKPOINT if run.ckdir else None
    result = fit(setting, train, run.data.index["val"], ckpt, part(0, ""), should_stop)
    # evaluation on CPU, through the same predict path the loaded artifact uses
    clf = CNNClassifier(result.model, setting.pre, run.classes, dict(run.mapping), device="cpu")
    metrics, test_probs = _evaluate(clf, run)
    members = _committee(run, setting, part, should_stop)
    if members:
        metrics["committee"] = committee_metrics(clf, members, run.data, run.classes)
    if should_stop is not None and should_stop():
        raise Cancelled("cancelled before the latency measurement")
    metrics["latency"] = _latency(clf, run)
    metrics["training"] = _training_summary(result, run)
    metrics.update(_studies(clf, run, setting, part, should_stop))
    if should_stop is not None and should_stop():
        raise Cancelled("cancelled before writing the artifact")
    write_cnn_artifact(run, setting, result, metrics, test_probs, members)
    if run.ckdir is not None:  # the run is complete: its resume state is no longer needed
        remove_checkpoints(run.ckdir)
    tell(1.0, f"done: test accuracy {metrics['test']['accuracy']}, majority {metrics['baseline']['accuracy']}")
    return run.out


def _prepare(run: TrainingRun) -> FitSetting:
    """Frames resized (and equalised) once, the preprocessing (with the training split's channel statistics),
    the network spec and the run's fingerprint."""
    data, p, kind = run.data, run.params, run.kind
    size = p.image_size or DEFAULT_IMAGE_SIZE[kind]
    if kind == "cnn" and size % 8:
        raise TrainingError(f"params.image_size: the cnn needs a multiple of 8, got {size}")
    try:
        # in chunks: resizing all frames at once would hold a float copy of every full-size frame
        prepared = torch.cat([prepare(data.images[i:i + 1024], size, p.equalize)
                              for i in range(0, len(data.images), 1024)])
    except ImageError as exc:
        raise TrainingError(f"images: {exc}") from None
    if p.normalize:
        mean, std = channel_stats(prepared[torch.from_numpy(data.index["train"])])
        pre = Preprocessing(image_size=size, equalize=p.equalize, mean=mean, std=std)
    else:
        pre = Preprocessing(image_size=size, equalize=p.equalize)
    dropout = p.dropout if p.dropout is not None else (0.5 if kind == "cnn" else 0.0)
    spec = {"kind": kind, "n_classes": len(run.classes), "image_size": size, "dropout": dropout}
    return FitSetting(prepared=prepared, soft=data.soft, spec=spec, pre=pre, params=p, seed=run.seed,
                      device=run.device, fingerprint=fingerprint(data, run.classes, kind, p, run.seed),
                      train_batch=noisy_batches(data.images, size, p) if p.noise_augment > 0 else None)


def _fitted_sizes(run: TrainingRun) -> list[int]:
    """The data-efficiency sizes that are fitted (those up to the training split's size)."""
    return [n for n in (run.params.data_efficiency or []) if n <= len(run.data.index["train"])]


def _committee(run: TrainingRun, setting: FitSetting, part: Parts, should_stop: ShouldStop | None) -> list[FitResult]:
    """The committee's added members (none for committee 1); their progress parts follow the studies'."""
    if run.params.committee <= 1:
        return []
    return train_members(setting, run.data, run.params.committee, run.ckdir, part, 1 + len(_fitted_sizes(run)),
                         should_stop)


def _progress_parts(run: TrainingRun, tell: Progress) -> Parts:
    """``part(i, label)``: the reporter of the i-th fit (0 the main one, then the data-efficiency fits, then the
    committee's added members). Each fit weighs its training size; evaluation and the studies' evaluation share
    the rest."""
    n_train = len(run.data.index["train"])
    sizes = _fitted_sizes(run)
    weights = [n_train] + sizes + [n_train] * (run.params.committee - 1)
    total = float(sum(weights)) * 1.05
    done_before = [sum(weights[:i]) for i in range(len(weights))]

    def part(i: int, label: str) -> Report:
        def report(fraction: float, message: str) -> None:
            tell(min(1.0, (done_before[i] + fraction * weights[i]) / total), f"{label}{message}")
        return report

    return part


def _evaluate(clf: CNNClassifier, run: TrainingRun) -> tuple[dict[str, Any], np.ndarray]:
    """Test and validation scores, the majority baseline, and the test split's probabilities."""
    data, classes = run.data, run.classes
    test_idx, val_idx, train_idx = data.index["test"], data.index["val"], data.index["train"]
    test_probs = (clf.predict(take(data.images, test_idx)) if len(test_idx)
                  else np.zeros((0, len(classes)), np.float32))
    metrics: dict[str, Any] = {
        "test": evaluate(test_probs, data.hard[test_idx], classes),
        "val": evaluate(clf.predict(take(data.images, val_idx)) if len(val_idx) else test_probs[:0],
                        data.hard[val_idx], classes),
        "baseline": majority_baseline(data.hard[train_idx], data.hard[test_idx], classes),
        "labels_compared": "argmax of the given vote distributions" if data.given_soft else "given labels",
    }
    # the confusion matrix of the validation split is not kept: test is the report
    metrics["val"].pop("confusion_matrix", None)
    metrics["val"].pop("per_class", None)
    return metrics, test_probs


def _latency(clf: CNNClassifier, run: TrainingRun) -> dict[str, Any]:
    test_idx = run.data.index["test"]
    frames = take(run.data.images, test_idx if len(test_idx) else run.data.index["train"])
    return measure_latency(clf.predict, frames, runs=run.params.latency_runs)


def _training_summary(result: FitResult, run: TrainingRun) -> dict[str, Any]:
    return {"epochs_run": result.epochs_run, "best_epoch": result.best_epoch,
            "stopped_early": result.stopped_early, "seconds": result.seconds,
            "resumed_from_epoch": result.resumed_from_epoch, "device": run.device.type,
            "class_weights": dict(zip(run.classes, result.class_weights, strict=True)),
            "prior_adjustment": dict(zip(run.classes, result.prior_adjustment, strict=True))}


def _studies(clf: CNNClassifier, run: TrainingRun, setting: FitSetting, part: Parts,
             should_stop: ShouldStop | None) -> dict[str, Any]:
    """The paper's two optional studies, those the parameters ask for."""
    p, data, out = run.params, run.data, {}
    if p.data_efficiency:
        out["data_efficiency"] = data_efficiency(setting, data, run.classes, run.ckdir, part, should_stop)
    if p.noise_robustness:
        test_idx = data.index["test"]
        out["noise_robustness"] = noise_robustness(clf, take(data.images, test_idx), data.hard[test_idx], p)
    return out
