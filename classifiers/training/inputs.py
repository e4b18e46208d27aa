"""The checks a training call passes before anything is trained, and the run's fingerprint.

``check_run`` turns the arguments of ``train_classifier`` into a :class:`TrainingRun`, whose data is
:class:`CheckedData` (frames stacked where they share a size, targets as normalised vote distributions, the split
as row positions), or raises one :class:`TrainingError` that names the argument or field and the problem.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from classifiers.artifact import ArtifactError
from classifiers.cnn import KINDS
from classifiers.data import LabelledFrames
from classifiers.params import TrainingError, TrainParams

SPLITS = ("train", "val", "test")
Images = np.ndarray | list[np.ndarray]


@dataclass
class CheckedData:
    images: Images
    soft: np.ndarray  # (N, C) float64, rows sum to 1
    hard: np.ndarray  # (N,) int64 argmax
    index: dict[str, np.ndarray]  # split -> positions
    given_soft: bool


@dataclass
class TrainingRun:
    """A checked call of ``train_classifier``."""

    data: CheckedData
    classes: list[str]
    mapping: dict[str, str]
    kind: str
    params: TrainParams
    seed: int
    snapshot: dict[str, Any]
    device: torch.device
    ckdir: Path | None  # where the resume state lives (created)
    out: Path
    overwrite: bool


def check_run(frames: LabelledFrames, out: str | os.PathLike[str], kind: str, snapshot: Any, params: Any, seed: Any,
              checkpoint_dir: str | os.PathLike[str] | None, overwrite: bool, overrides: Mapping[str, Any],
              ) -> TrainingRun:
    p = TrainParams.from_mapping(params, **overrides)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise TrainingError(f"seed: must be an integer, got {seed!r}")
    if snapshot is not None and not isinstance(snapshot, Mapping):
        raise TrainingError("snapshot: must be an object like {'id': ..., 'hash': ...}")
    if kind != "resnet18" and p.pretrained_weights:
        raise TrainingError("params.pretrained_weights: only the resnet18 kind takes pretrained weights")
    if p.pretrained_weights and not Path(p.pretrained_weights).is_file():
        raise TrainingError(f"params.pretrained_weights: {p.pretrained_weights}: no such file")
    data = check_inputs(frames, kind, p.soft_labels)
    out = Path(out)
    if out.exists() and not overwrite:
        raise ArtifactError(f"{out}: already exists")
    device = resolve_device(p.device)
    ckdir = Path(checkpoint_dir) if checkpoint_dir is not None else None
    if ckdir is not None:
        ckdir.mkdir(parents=True, exist_ok=True)
    return TrainingRun(data=data, classes=list(frames.classes), mapping=dict(frames.mapping), kind=kind, params=p,
                       seed=seed, snapshot=dict(snapshot or {}), device=device, ckdir=ckdir, out=out,
                       overwrite=overwrite)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise TrainingError(f"params.device: {name!r} asked for but no CUDA device is available")
    return dev


def take(images: Images, idx: np.ndarray) -> Images:
    """The frames at positions ``idx`` (a stacked array or a list of frames of different sizes)."""
    return images[idx] if isinstance(images, np.ndarray) else [images[i] for i in idx]


def check_inputs(data: LabelledFrames, kind: str, soft_labels: bool) -> CheckedData:
    if kind not in KINDS:
        raise TrainingError(f"kind: unknown classifier kind {kind!r} (choose from {', '.join(KINDS)})")
    _check_classes(data.classes, data.mapping)
    images = _check_images(data.images)
    soft, given_soft = _check_targets(data.targets, len(images), len(data.classes), soft_labels)
    index = _check_split(data.split, len(images))
    return CheckedData(images, soft, soft.argmax(axis=1), index, given_soft)


def _check_classes(classes: Any, mapping: Any) -> None:
    if not isinstance(classes, Sequence) or isinstance(classes, str) or len(classes) < 2 \
            or not all(isinstance(c, str) and c for c in classes):
        raise TrainingError("classes: must be a list of at least two label strings")
    if len(set(classes)) != len(classes):
        raise TrainingError(f"classes: labels repeat in {list(classes)}")
    if not isinstance(mapping, Mapping) or not all(isinstance(v, str) for v in mapping.values()):
        raise TrainingError("mapping: must be an object of label -> triple string")
    missing = [c for c in classes if c not in mapping]
    if missing:
        raise TrainingError(f"mapping: no triple for classes {missing}")


def _check_images(images: Any) -> Images:
    if isinstance(images, np.ndarray):
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[3] != 3:
            raise TrainingError(f"images: expected uint8 (N, H, W, 3), got {images.dtype} {tuple(images.shape)}")
        imgs: Images = images
    elif isinstance(images, Sequence) and not isinstance(images, str):
        imgs = [np.asarray(x) for x in images]
        for i, x in enumerate(imgs):
            if x.dtype != np.uint8 or x.ndim != 3 or x.shape[2] != 3:
                raise TrainingError(f"images[{i}]: expected uint8 (H, W, 3), got {x.dtype} {tuple(x.shape)}")
        if imgs and len({x.shape for x in imgs}) == 1:
            imgs = np.stack(imgs)
    else:
        raise TrainingError("images: expected a uint8 array (N, H, W, 3) or a list of (H, W, 3) arrays")
    if len(imgs) == 0:
        raise TrainingError("images: no images")
    return imgs


def _check_targets(targets: Any, n: int, c: int, soft_labels: bool) -> tuple[np.ndarray, bool]:
    """(N, C) float64 distributions, and whether distributions (not class indices) were given."""
    t = np.asarray(targets)
    if t.ndim == 1:
        if len(t) != n:
            raise TrainingError(f"targets: {len(t)} labels for {n} images")
        if not (np.issubdtype(t.dtype, np.integer) or (np.issubdtype(t.dtype, np.floating)
                                                       and np.all(t == np.round(t)))):
            raise TrainingError(f"targets: class indices must be integers, got dtype {t.dtype}")
        if t.min() < 0 or t.max() >= c:
            raise TrainingError(f"targets: class indices must lie in [0, {c - 1}], found {t.min()}..{t.max()}")
        return np.eye(c, dtype=np.float64)[t.astype(np.int64)], False
    if t.ndim != 2:
        raise TrainingError(f"targets: expected (N,) class indices or (N, C) soft labels, got shape {t.shape}")
    if t.shape != (n, c):
        raise TrainingError(f"targets: soft labels must have shape ({n}, {c}), got {t.shape}")
    soft = t.astype(np.float64)
    if not np.all(np.isfinite(soft)) or soft.min() < 0:
        raise TrainingError("targets: soft labels must be finite and >= 0")
    sums = soft.sum(axis=1, keepdims=True)
    empty = np.flatnonzero(sums[:, 0] <= 0)
    if len(empty):
        raise TrainingError(f"targets: soft label rows without any mass (e.g. row {int(empty[0])})")
    soft = soft / sums
    if not soft_labels:
        soft = np.eye(c, dtype=np.float64)[soft.argmax(axis=1)]
    return soft, True


def _check_split(split: Any, n: int) -> dict[str, np.ndarray]:
    s = np.asarray(split)
    if s.shape != (n,):
        raise TrainingError(f"split: expected {n} entries of train/val/test, got shape {s.shape}")
    bad = sorted({str(v) for v in s.tolist()} - set(SPLITS))
    if bad:
        raise TrainingError(f"split: unknown value(s) {bad} (use train, val, test)")
    index = {name: np.flatnonzero(s == name) for name in SPLITS}
    if len(index["train"]) < 2:
        raise TrainingError(f"split: at least two training images are needed, got {len(index['train'])}")
    return index


def fingerprint(data: CheckedData, classes: Sequence[str], kind: str, params: TrainParams, seed: int) -> str:
    """What a resume state must match: the frames, targets, split, classes, kind, seed and the parameters that
    change the result (not latency runs, stop-check interval or device)."""
    h = hashlib.sha256()
    if isinstance(data.images, np.ndarray):
        h.update(np.ascontiguousarray(data.images).tobytes())
    else:
        for img in data.images:
            h.update(str(img.shape).encode())
            h.update(np.ascontiguousarray(img).tobytes())
    h.update(data.soft.astype(np.float32).tobytes())
    for name in SPLITS:
        h.update(data.index[name].astype(np.int64).tobytes())
    relevant = {k: v for k, v in params.to_dict().items() if k not in ("latency_runs", "check_every", "device")}
    h.update(json.dumps({"classes": list(classes), "kind": kind, "seed": seed, "params": relevant},
                        sort_keys=True).encode())
    return h.hexdigest()
