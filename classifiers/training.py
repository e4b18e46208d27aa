"""Training of the CNN and ResNet-18 difficulty classifiers into an artifact.

``train_classifier`` takes plain data (uint8 frames, labels or vote distributions, the snapshot's
episode-level split, the project's classes and the label -> triple mapping), trains with the paper's
recipe, evaluates on the held-out test split and writes an artifact atomically. It reports progress,
stops cooperatively (:class:`Cancelled`, nothing written at ``out``) and resumes from the per-epoch
state it keeps in ``checkpoint_dir``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from classifiers.artifact import ArtifactError, Manifest, write_artifact
from classifiers.atomic import atomic_path, write_text_atomic
from classifiers.cnn import (
    DEFAULT_IMAGE_SIZE,
    KINDS,
    WEIGHTS,
    CNNClassifier,
    build_model,
    load_backbone_weights,
)
from classifiers.cnn import save_weights as _save_weights
from classifiers.errors import Cancelled
from classifiers.evaluation import (
    PAPER_NOISE_SIGMAS,
    PAPER_TRAIN_SIZES,
    evaluate,
    majority_baseline,
    measure_latency,
    plot_confusion,
)
from classifiers.preprocess import ImageError, Preprocessing, add_noise, channel_stats, prepare

SPLITS = ("train", "val", "test")
MONITORS = ("val_loss", "val_accuracy", "val_balanced_accuracy")
# Named starting points (``params={"preset": NAME, ...}``); measured in bench/classifier_study.py, see
# docs/classifiers.md. "paper": the appendix's recipe as written, both balancing corrections at once.
PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "paper": {"balanced_sampling": True, "class_weighting": True, "equalize": True, "image_size": None},
}
CHECKPOINT = "train_state.pt"
STUDIES = "studies.json"
Progress = Callable[[float, str], None]
ShouldStop = Callable[[], bool]


class TrainingError(ValueError):
    """Bad input to training; the message names the argument or parameter and the problem."""


@dataclass
class TrainParams:
    """Training parameters; defaults follow the paper's appendix table where it gives one, except that class
    balance is corrected once (sampling), not twice (sampling and loss weights): see ``PRESETS["paper"]`` and
    docs/classifiers.md. ``from_mapping({"preset": NAME, ...})`` starts from a named preset."""

    image_size: int | None = None  # None: 32 for cnn (the paper), 96 for resnet18
    epochs: int = 100
    patience: int = 15  # early stopping; the best epoch's weights are kept
    monitor: str = "val_loss"  # what early stopping watches: val_loss, val_accuracy or val_balanced_accuracy
    batch_size: int = 64
    lr: float = 1e-3  # Adam
    weight_decay: float = 0.0
    dropout: float | None = None  # None: 0.5 for cnn (the paper), none for resnet18 (torchvision's head)
    balanced_sampling: bool = True  # draw samples with weight n / (n_classes x class_count)
    # the same inverse-frequency weights on each class's loss term; off by default: together with the
    # sampling it corrects the imbalance twice (rare classes end up over-predicted; the paper lists both)
    class_weighting: bool = False
    soft_labels: bool = True  # (N, C) targets train against the vote distribution; False: its argmax
    # undo the balancing at the end: add log(training prior) - log(prior the balancing trained under) to the
    # output bias (logit adjustment), so argmax answers for the label frequencies of the data, not a uniform
    # prior; validation (early stopping) scores the adjusted outputs. No effect without balancing.
    prior_correction: bool = False
    augment: bool = True
    flip: bool = True  # horizontal, p = 0.5
    rotation: float = 15.0  # degrees, uniform in [-r, r]
    color_jitter: list[float] = field(default_factory=lambda: [0.2, 0.2, 0.2, 0.0])  # brightness contrast saturation hue
    equalize: bool = True
    # sensor-noise augmentation: half the training images get N(0, sigma^2) on [0, 1] with sigma uniform in
    # [0, noise_augment], on the stored frame BEFORE resizing and equalisation, where the noise study puts
    # its noise (equalisation stretches a flat background's noise over the whole range); 0: off (the paper)
    noise_augment: float = 0.0
    normalize: bool = True  # per-channel mean/std of the training split; False: mean = std = 0.5
    pretrained_weights: str | None = None  # resnet18 only: a local torchvision state dict file
    data_efficiency: list[int] | None = None  # train sizes to study ([] or None: skip); True: the paper's
    noise_robustness: list[float] | None = None  # sigmas to study; True: the paper's
    noise_seed: int = 42
    latency_runs: int = 200
    device: str = "auto"  # auto: cuda when available
    check_every: int = 5  # batches between should_stop() calls
    preset: str | None = None  # the PRESETS entry these parameters started from (recorded; see from_mapping)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | TrainParams | None, **overrides: Any) -> TrainParams:
        """Parameters from a dict of fields (or a TrainParams) and keyword overrides. A ``preset`` key sets
        the fields of ``PRESETS[preset]`` first; fields given beside it win."""
        if isinstance(data, TrainParams):
            given = dict(overrides)
            base = data.to_dict()
        else:
            if data is not None and not isinstance(data, Mapping):
                raise TrainingError(f"params: expected an object of training parameters, got {type(data).__name__}")
            given = {**dict(data or {}), **overrides}
            base = {}
        if given.get("preset") is not None:
            name = given["preset"]
            if not isinstance(name, str) or name not in PRESETS:
                raise TrainingError(f"params.preset: unknown preset {name!r} (known: {', '.join(PRESETS)})")
            base.update(PRESETS[name])
        base.update(given)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(base) - names)
        if unknown:
            raise TrainingError(f"params: unknown parameter(s) {unknown} (known: {', '.join(sorted(names))})")
        p = cls(**base)
        p._check()
        return p

    def _check(self) -> None:
        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise TrainingError(f"params.{name}: {what}, got {getattr(self, name)!r}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        need(self.image_size is None or (is_int(self.image_size) and self.image_size >= 8), "image_size",
             "must be an integer >= 8 or null")
        for name in ("epochs", "batch_size", "check_every"):
            need(is_int(getattr(self, name)) and getattr(self, name) >= 1, name, "must be an integer >= 1")
        for name in ("patience", "latency_runs", "noise_seed"):
            need(is_int(getattr(self, name)) and getattr(self, name) >= 0, name, "must be an integer >= 0")
        need(isinstance(self.lr, int | float) and self.lr > 0, "lr", "must be a number > 0")
        need(isinstance(self.weight_decay, int | float) and self.weight_decay >= 0, "weight_decay", "must be >= 0")
        need(self.dropout is None or (isinstance(self.dropout, int | float) and 0 <= self.dropout < 1), "dropout",
             "must be in [0, 1) or null")
        need(isinstance(self.rotation, int | float) and 0 <= self.rotation <= 180, "rotation", "must be in [0, 180]")
        need(isinstance(self.noise_augment, int | float) and not isinstance(self.noise_augment, bool)
             and 0 <= self.noise_augment <= 1, "noise_augment", "must be a noise sigma in [0, 1] (0: off)")
        need(isinstance(self.color_jitter, list | tuple) and len(self.color_jitter) == 4
             and all(isinstance(v, int | float) and v >= 0 for v in self.color_jitter)
             and self.color_jitter[3] <= 0.5, "color_jitter",
             "must be [brightness, contrast, saturation, hue], each >= 0, hue <= 0.5")
        self.color_jitter = [float(v) for v in self.color_jitter]
        need(self.monitor in MONITORS, "monitor", f"must be one of {', '.join(MONITORS)}")
        need(self.preset is None or self.preset in PRESETS, "preset", f"must be one of {', '.join(PRESETS)} or null")
        need(self.device in ("auto", "cpu", "cuda") or str(self.device).startswith("cuda:"), "device",
             "must be auto, cpu or cuda[:N]")
        if self.data_efficiency is True:
            self.data_efficiency = list(PAPER_TRAIN_SIZES)
        if self.noise_robustness is True:
            self.noise_robustness = list(PAPER_NOISE_SIGMAS)
        if self.data_efficiency is False:
            self.data_efficiency = None
        if self.noise_robustness is False:
            self.noise_robustness = None
        need(self.data_efficiency is None or (isinstance(self.data_efficiency, list | tuple)
             and all(is_int(v) and v >= 2 for v in self.data_efficiency)), "data_efficiency",
             "must be a list of training sizes >= 2, true (the paper's) or null")
        need(self.noise_robustness is None or (isinstance(self.noise_robustness, list | tuple)
             and all(isinstance(v, int | float) and v >= 0 for v in self.noise_robustness)), "noise_robustness",
             "must be a list of sigmas >= 0, true (the paper's) or null")
        for name in ("balanced_sampling", "class_weighting", "soft_labels", "prior_correction", "augment", "flip",
                     "equalize", "normalize"):
            need(isinstance(getattr(self, name), bool), name, "must be true or false")


# ---------------------------------------------------------------------------------------------
# class balance (the paper: weights = n_samples / (n_classes x class_counts))


def class_balance_weights(targets: np.ndarray) -> np.ndarray:
    """Inverse-frequency weight per class from (N, C) soft/one-hot targets (class count = the vote
    mass of the class). n_classes counts the classes that occur; a class that does not occur gets 0."""
    counts = np.asarray(targets, dtype=np.float64).sum(axis=0)
    present = counts > 0
    weights = np.zeros_like(counts)
    weights[present] = counts.sum() / (present.sum() * counts[present])
    return weights


def sample_weights(targets: np.ndarray) -> np.ndarray:
    """Per-sample draw weight: its target's expected class weight (the paper's formula for hard labels)."""
    return np.asarray(targets, dtype=np.float64) @ class_balance_weights(targets)


def prior_adjustment(targets: np.ndarray, balanced_sampling: bool, class_weighting: bool) -> np.ndarray:
    """log p(c) - log pi(c) per class: p the class mass of the (N, C) training targets, pi the class mass the
    loss sees under the balancing (sampling draws with ``sample_weights``, weighting multiplies each class's
    term). Added to a model's logits it turns answers for pi into answers for p (Bayes' rule: p(x | c) is the
    same under both). 0 for classes without mass, and everywhere when nothing is balanced."""
    t = np.asarray(targets, dtype=np.float64)
    mass = t.sum(axis=0)
    seen = (sample_weights(t) @ t) if balanced_sampling else mass.copy()
    if class_weighting:
        seen = seen * class_balance_weights(t)
    out = np.zeros(t.shape[1])
    present = mass > 0
    out[present] = np.log(mass[present] / mass[present].sum()) - np.log(seen[present] / seen[present].sum())
    return out


def _output_layer(model: nn.Module) -> nn.Linear:
    # the classification layer is the last Linear registered (PaperCNN's head[-1], ResNet-18's fc)
    return [m for m in model.modules() if isinstance(m, nn.Linear)][-1]


# ---------------------------------------------------------------------------------------------
# input checks


@dataclass
class _Data:
    images: np.ndarray | list[np.ndarray]
    soft: np.ndarray  # (N, C) float64, rows sum to 1
    hard: np.ndarray  # (N,) int64 argmax
    index: dict[str, np.ndarray]  # split -> positions
    given_soft: bool


def _check_inputs(images: Any, targets: Any, split: Any, classes: Any, mapping: Any, kind: str,
                  soft_labels: bool) -> _Data:
    if kind not in KINDS:
        raise TrainingError(f"kind: unknown classifier kind {kind!r} (choose from {', '.join(KINDS)})")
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

    if isinstance(images, np.ndarray):
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[3] != 3:
            raise TrainingError(f"images: expected uint8 (N, H, W, 3), got {images.dtype} {tuple(images.shape)}")
        n = len(images)
        imgs: np.ndarray | list[np.ndarray] = images
    elif isinstance(images, Sequence) and not isinstance(images, str):
        imgs = [np.asarray(x) for x in images]
        for i, x in enumerate(imgs):
            if x.dtype != np.uint8 or x.ndim != 3 or x.shape[2] != 3:
                raise TrainingError(f"images[{i}]: expected uint8 (H, W, 3), got {x.dtype} {tuple(x.shape)}")
        if imgs and len({x.shape for x in imgs}) == 1:
            imgs = np.stack(imgs)
        n = len(imgs)
    else:
        raise TrainingError("images: expected a uint8 array (N, H, W, 3) or a list of (H, W, 3) arrays")
    if n == 0:
        raise TrainingError("images: no images")

    t = np.asarray(targets)
    c = len(classes)
    if t.ndim == 1:
        if len(t) != n:
            raise TrainingError(f"targets: {len(t)} labels for {n} images")
        if not (np.issubdtype(t.dtype, np.integer) or (np.issubdtype(t.dtype, np.floating)
                                                       and np.all(t == np.round(t)))):
            raise TrainingError(f"targets: class indices must be integers, got dtype {t.dtype}")
        if t.min() < 0 or t.max() >= c:
            raise TrainingError(f"targets: class indices must lie in [0, {c - 1}], found {t.min()}..{t.max()}")
        soft = np.eye(c, dtype=np.float64)[t.astype(np.int64)]
        given_soft = False
    elif t.ndim == 2:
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
        given_soft = True
        if not soft_labels:
            soft = np.eye(c, dtype=np.float64)[soft.argmax(axis=1)]
    else:
        raise TrainingError(f"targets: expected (N,) class indices or (N, C) soft labels, got shape {t.shape}")

    s = np.asarray(split)
    if s.shape != (n,):
        raise TrainingError(f"split: expected {n} entries of train/val/test, got shape {s.shape}")
    bad = sorted({str(v) for v in s.tolist()} - set(SPLITS))
    if bad:
        raise TrainingError(f"split: unknown value(s) {bad} (use train, val, test)")
    index = {name: np.flatnonzero(s == name) for name in SPLITS}
    if len(index["train"]) < 2:
        raise TrainingError(f"split: at least two training images are needed, got {len(index['train'])}")
    return _Data(imgs, soft, soft.argmax(axis=1), index, given_soft)


def _fingerprint(data: _Data, classes: Sequence[str], kind: str, params: TrainParams, seed: int) -> str:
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


# ---------------------------------------------------------------------------------------------
# the training loop


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise TrainingError(f"params.device: {name!r} asked for but no CUDA device is available")
    return dev


def _augmenter(params: TrainParams) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """Batched augmentation of uint8 (B, 3, S, S) frames with parameters drawn per image from torch's
    (seeded) RNG: horizontal flip (p = 0.5), rotation uniform in [-r, r] (bilinear, black fill) and colour
    jitter (brightness, contrast, saturation factors uniform in [1 - v, 1 + v], hue shift in [-h, h], applied
    in that order), the operations of torchvision's RandomHorizontalFlip, RandomRotation and ColorJitter.
    One batched pass instead of a per-image loop of torchvision transforms: a quarter of a CPU epoch saved."""
    b, c, s, h = params.color_jitter
    if not params.augment or not (params.flip or params.rotation > 0 or any(v > 0 for v in (b, c, s, h))):
        return None
    from torchvision.transforms.v2 import functional as TF

    def uniform(n: int, half_width: float, centre: float) -> torch.Tensor:
        return centre + (torch.rand(n) * 2 - 1) * half_width

    def apply(batch: torch.Tensor) -> torch.Tensor:
        n = batch.shape[0]
        x = batch.to(torch.float32) / 255.0
        if params.flip:
            flip = torch.rand(n) < 0.5
            x = torch.where(flip.view(n, 1, 1, 1), x.flip(-1), x)
        if params.rotation > 0:
            angle = torch.deg2rad(uniform(n, params.rotation, 0.0))
            cos, sin = torch.cos(angle), torch.sin(angle)
            theta = torch.stack([torch.stack([cos, -sin, torch.zeros(n)], 1),
                                 torch.stack([sin, cos, torch.zeros(n)], 1)], 1)
            grid = F.affine_grid(theta, list(x.shape), align_corners=False)
            x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        view = (n, 1, 1, 1)
        if b > 0:
            x = (x * uniform(n, b, 1.0).clamp_min(0).view(view)).clamp(0, 1)
        if c > 0:
            mean = TF.rgb_to_grayscale(x).mean(dim=(1, 2, 3), keepdim=True)
            x = (mean + (x - mean) * uniform(n, c, 1.0).clamp_min(0).view(view)).clamp(0, 1)
        if s > 0:
            grey = TF.rgb_to_grayscale(x)
            x = (grey + (x - grey) * uniform(n, s, 1.0).clamp_min(0).view(view)).clamp(0, 1)
        if h > 0:
            x = torch.stack([TF.adjust_hue(img, float(shift)) for img, shift in zip(x, uniform(n, h, 0.0),
                                                                                     strict=True)])
        return (x * 255.0).round().to(torch.uint8)

    return apply


def _soft_cross_entropy(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    """Categorical cross-entropy against (B, C) distributions; class weights scale each class's term
    and the mean is over the batch (Keras' class_weight)."""
    logp = F.log_softmax(logits, dim=1)
    terms = target * logp if weight is None else target * weight * logp
    return -terms.sum(dim=1).mean()


@dataclass
class _FitResult:
    model: nn.Module
    history: list[dict[str, float | None]]
    epochs_run: int
    best_epoch: int
    stopped_early: bool
    seconds: float
    class_weights: list[float]
    resumed_from_epoch: int
    pretrained: dict[str, Any] | None
    prior_adjustment: list[float]


def _rng_state(device: torch.device) -> dict[str, Any]:
    state = {"cpu": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: Mapping[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["cpu"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


@contextlib.contextmanager
def _own_rng(seed: int, device: torch.device) -> Iterator[None]:
    # the caller's global RNG is left as it was: training draws from a forked, seeded one
    devices = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        yield


def _noisy_batches(images: np.ndarray | list[np.ndarray], size: int, params: TrainParams,
                   ) -> Callable[[np.ndarray], torch.Tensor]:
    """rows -> prepared uint8 training batch, half of it with sensor noise on the stored frames (torch's
    seeded RNG, so a resumed run draws what an uninterrupted one does)."""
    def noisy(img: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(np.asarray(img)).to(torch.float32) / 255.0
        single = x.ndim == 3  # one (H, W, 3) frame of a list of frames of different sizes
        x = x[None] if single else x
        n = x.shape[0]
        sigma = (torch.rand(n) * params.noise_augment * (torch.rand(n) < 0.5)).view(n, 1, 1, 1)
        x = (x + sigma * torch.randn(x.shape)).clamp_(0.0, 1.0)
        out = (x * 255.0).round_().to(torch.uint8).numpy()
        return out[0] if single else out

    def batch(rows: np.ndarray) -> torch.Tensor:
        picked = _take(images, rows)
        out = noisy(picked) if isinstance(picked, np.ndarray) else [noisy(a) for a in picked]
        return prepare(out, size, params.equalize)

    return batch


def _fit(prepared: torch.Tensor, soft: np.ndarray, train_idx: np.ndarray, val_idx: np.ndarray,
         spec: dict[str, Any], pre: Preprocessing, params: TrainParams, seed: int, device: torch.device,
         ckpt: Path | None, fingerprint: str, report: Callable[[float, str], None],
         should_stop: ShouldStop | None,
         train_batch: Callable[[np.ndarray], torch.Tensor] | None = None) -> _FitResult:
    """Train one network; ``report(fraction_of_this_fit, message)``. ``train_batch(rows)``: the training
    batch when it is not ``prepared[rows]`` (noise augmentation); validation always reads ``prepared``."""
    t0 = time.perf_counter()
    with _own_rng(seed, device):
        model = build_model(spec)
        pretrained = load_backbone_weights(model, params.pretrained_weights) if params.pretrained_weights else None
        # channels-last: about a third faster on CPU for these small convolutions (and max-pooling)
        model.to(device, memory_format=torch.channels_last)
        opt = torch.optim.Adam(model.parameters(), lr=params.lr, weight_decay=params.weight_decay)
        train_soft = soft[train_idx]
        cw = class_balance_weights(train_soft)
        weight = torch.tensor(cw, dtype=torch.float32, device=device) if params.class_weighting else None
        draw = torch.tensor(sample_weights(train_soft), dtype=torch.float64)
        adjust = torch.tensor(prior_adjustment(train_soft, params.balanced_sampling, params.class_weighting)
                              if params.prior_correction else np.zeros(train_soft.shape[1]), dtype=torch.float32)
        augment = _augmenter(params)
        y_all = torch.tensor(soft, dtype=torch.float32)
        x_val = pre.normalize(prepared[val_idx]) if len(val_idx) else None
        y_val = y_all[val_idx]

        state: dict[str, Any] = {"epoch": 0, "history": [], "best_val": float("inf"), "best_epoch": 0,
                                 "bad_epochs": 0, "best_state": None, "done": False}
        resumed = 0
        if ckpt is not None and ckpt.is_file():
            try:
                saved = torch.load(str(ckpt), map_location="cpu", weights_only=True)
            except Exception as exc:
                raise TrainingError(f"{ckpt}: checkpoint cannot be read ({exc}); delete it to start over") from None
            if saved.get("fingerprint") != fingerprint:
                raise TrainingError(f"{ckpt}: checkpoint belongs to a different training run; delete it to start over")
            model.load_state_dict(saved["model"])
            opt.load_state_dict(saved["optimizer"])
            _set_rng_state(saved["rng"], device)
            state = {k: saved[k] for k in state}
            resumed = int(state["epoch"])
            report(1.0 if state["done"] else resumed / params.epochs, f"resumed after epoch {resumed}")

        n_train = len(train_idx)
        bs = params.batch_size
        epoch = int(state["epoch"])
        while not state["done"] and epoch < params.epochs:
            if should_stop is not None and should_stop():
                raise Cancelled(f"cancelled before epoch {epoch + 1}")
            order = (torch.multinomial(draw, n_train, replacement=True) if params.balanced_sampling
                     else torch.randperm(n_train))
            model.train()
            total, seen = 0.0, 0
            for b, start in enumerate(range(0, n_train, bs)):
                if should_stop is not None and b % params.check_every == 0 and b and should_stop():
                    raise Cancelled(f"cancelled in epoch {epoch + 1}")
                pick = order[start:start + bs].numpy()
                if len(pick) < 2:  # BatchNorm cannot train on one sample; it is drawn again next epoch
                    continue
                rows = train_idx[pick]
                xb = train_batch(rows) if train_batch is not None else prepared[torch.from_numpy(rows)]
                if augment is not None:
                    xb = augment(xb)
                xb = pre.normalize(xb).to(device).contiguous(memory_format=torch.channels_last)
                yb = y_all[torch.from_numpy(rows)].to(device)
                loss = _soft_cross_entropy(model(xb), yb, weight)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += loss.item() * len(rows)
                seen += len(rows)
            epoch += 1
            entry: dict[str, float | None] = {"epoch": epoch, "train_loss": round(total / max(seen, 1), 6),
                                              "val_loss": None, "val_accuracy": None,
                                              "val_balanced_accuracy": None}
            if x_val is not None:
                model.eval()
                with torch.inference_mode():
                    logits = torch.cat([model(x_val[i:i + 256].to(device).contiguous(
                                            memory_format=torch.channels_last)).float().cpu()
                                        for i in range(0, len(x_val), 256)]) + adjust
                val_loss = float(_soft_cross_entropy(logits, y_val, None))
                entry["val_loss"] = round(val_loss, 6)
                pred, given = logits.argmax(1), y_val.argmax(1)
                entry["val_accuracy"] = round(float((pred == given).float().mean()), 6)
                recalls = [float((pred[given == c] == c).float().mean()) for c in given.unique()]
                entry["val_balanced_accuracy"] = round(float(np.mean(recalls)), 6)
                # lower is better for all three: accuracies enter negated
                score = val_loss if params.monitor == "val_loss" else -float(entry[params.monitor] or 0.0)
                if score < state["best_val"]:
                    state["best_val"], state["best_epoch"], state["bad_epochs"] = score, epoch, 0
                    state["best_state"] = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
                else:
                    state["bad_epochs"] += 1
            else:
                state["best_epoch"] = epoch
            state["history"].append(entry)
            state["epoch"] = epoch
            stop_early = x_val is not None and state["bad_epochs"] >= params.patience
            if stop_early or epoch >= params.epochs:
                state["done"] = True
                if state["best_state"] is not None:
                    model.load_state_dict(state["best_state"])
            if ckpt is not None:
                with atomic_path(ckpt) as tmp:
                    torch.save({"fingerprint": fingerprint, "model": model.state_dict(),
                                "optimizer": opt.state_dict(), "rng": _rng_state(device), **state}, str(tmp))
            msg = f"epoch {epoch}/{params.epochs} train loss {entry['train_loss']:.4f}"
            if entry["val_loss"] is not None:
                msg += f" val loss {entry['val_loss']:.4f} val acc {entry['val_accuracy']:.3f}"
            if stop_early:
                msg += f" (early stop, best epoch {state['best_epoch']})"
            report(1.0 if state["done"] else epoch / params.epochs, msg)

    model.eval()
    if params.prior_correction:  # folded in after the loop: a resumed finished run must not add it twice
        with torch.no_grad():
            _output_layer(model).bias.add_(adjust.to(device))
    history = list(state["history"])
    return _FitResult(model=model.cpu(), history=history, epochs_run=int(state["epoch"]),
                      best_epoch=int(state["best_epoch"]),
                      stopped_early=bool(state["done"]) and int(state["epoch"]) < params.epochs,
                      seconds=round(time.perf_counter() - t0, 3), class_weights=[round(float(w), 6) for w in cw],
                      resumed_from_epoch=resumed, pretrained=pretrained,
                      prior_adjustment=[round(float(v), 6) for v in adjust])


# ---------------------------------------------------------------------------------------------
# the public entry point


def _take(images: np.ndarray | list[np.ndarray], idx: np.ndarray) -> np.ndarray | list[np.ndarray]:
    return images[idx] if isinstance(images, np.ndarray) else [images[i] for i in idx]


def train_classifier(
    images: np.ndarray | Sequence[np.ndarray],
    targets: np.ndarray,
    split: Sequence[str] | np.ndarray,
    classes: Sequence[str],
    mapping: Mapping[str, str],
    out: str | os.PathLike[str],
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
    """Train a ``cnn`` or ``resnet18`` classifier and write its artifact at ``out``; returns ``out``.

    images: RGB uint8 (N, H, W, 3) or a list of (H, W, 3); targets: (N,) class indices into
    ``classes`` or (N, C) vote distributions; split: (N,) of "train"/"val"/"test" (val drives early
    stopping, test is held out for the metrics). ``params`` (a :class:`TrainParams` or a dict of its
    fields) and keyword ``overrides`` set the training parameters. Deterministic for a seed on CPU.
    """
    p = TrainParams.from_mapping(params, **overrides)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise TrainingError(f"seed: must be an integer, got {seed!r}")
    if snapshot is not None and not isinstance(snapshot, Mapping):
        raise TrainingError("snapshot: must be an object like {'id': ..., 'hash': ...}")
    if kind != "resnet18" and p.pretrained_weights:
        raise TrainingError("params.pretrained_weights: only the resnet18 kind takes pretrained weights")
    if p.pretrained_weights and not Path(p.pretrained_weights).is_file():
        raise TrainingError(f"params.pretrained_weights: {p.pretrained_weights}: no such file")
    data = _check_inputs(images, targets, split, classes, mapping, kind, p.soft_labels)
    out = Path(out)
    if out.exists() and not overwrite:
        raise ArtifactError(f"{out}: already exists")
    classes = list(classes)
    device = _device(p.device)
    ckdir = Path(checkpoint_dir) if checkpoint_dir is not None else None
    if ckdir is not None:
        ckdir.mkdir(parents=True, exist_ok=True)
    tell = progress or (lambda fraction, message: None)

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
    spec = {"kind": kind, "n_classes": len(classes), "image_size": size, "dropout": dropout}
    fingerprint = _fingerprint(data, classes, kind, p, seed)

    # progress: each fit weighs its training size; evaluation and studies' evaluation share the rest
    sizes = [n for n in (p.data_efficiency or []) if n <= len(data.index["train"])]
    weights = [len(data.index["train"])] + sizes
    total = float(sum(weights)) * 1.05
    done_before = [sum(weights[:i]) for i in range(len(weights))]

    def part(i: int, label: str) -> Callable[[float, str], None]:
        def report(fraction: float, message: str) -> None:
            tell(min(1.0, (done_before[i] + fraction * weights[i]) / total), f"{label}{message}")
        return report

    tell(0.0, f"training {kind} on {len(data.index['train'])} images ({device.type})")
    train_batch = _noisy_batches(data.images, size, p) if p.noise_augment > 0 else None
    fit = _fit(prepared, data.soft, data.index["train"], data.index["val"], spec, pre, p, seed, device,
               ckdir / CHECKPOINT if ckdir else None, fingerprint, part(0, ""), should_stop, train_batch)
    clf = CNNClassifier(fit.model, pre, classes, dict(mapping), device="cpu")

    # evaluation on CPU, through the same predict path the loaded artifact uses
    test_idx, val_idx, train_idx = data.index["test"], data.index["val"], data.index["train"]
    test_images = _take(data.images, test_idx)
    test_probs = clf.predict(test_images) if len(test_idx) else np.zeros((0, len(classes)), np.float32)
    metrics: dict[str, Any] = {
        "test": evaluate(test_probs, data.hard[test_idx], classes),
        "val": evaluate(clf.predict(_take(data.images, val_idx)) if len(val_idx) else test_probs[:0],
                        data.hard[val_idx], classes),
        "baseline": majority_baseline(data.hard[train_idx], data.hard[test_idx], classes),
        "labels_compared": "argmax of the given vote distributions" if data.given_soft else "given labels",
    }
    for key in ("val",):  # the confusion matrix of the validation split is not kept: test is the report
        metrics[key].pop("confusion_matrix", None)
        metrics[key].pop("per_class", None)
    if should_stop is not None and should_stop():
        raise Cancelled("cancelled before the latency measurement")
    lat_images = test_images if len(test_idx) else _take(data.images, train_idx)
    metrics["latency"] = measure_latency(clf.predict, lat_images, runs=p.latency_runs)
    metrics["training"] = {"epochs_run": fit.epochs_run, "best_epoch": fit.best_epoch,
                           "stopped_early": fit.stopped_early, "seconds": fit.seconds,
                           "resumed_from_epoch": fit.resumed_from_epoch, "device": device.type,
                           "class_weights": dict(zip(classes, fit.class_weights, strict=True)),
                           "prior_adjustment": dict(zip(classes, fit.prior_adjustment, strict=True))}

    # the paper's two optional studies
    if p.data_efficiency:
        metrics["data_efficiency"] = _data_efficiency(prepared, data, classes, spec, pre, p, seed, device, ckdir,
                                                      fingerprint, part, should_stop, train_batch)
    if p.noise_robustness:
        metrics["noise_robustness"] = _noise_robustness(clf, test_images, data.hard[test_idx], p)
    if should_stop is not None and should_stop():
        raise Cancelled("cancelled before writing the artifact")

    counts = {c: round(float(v), 3) for c, v in zip(classes, data.soft[train_idx].sum(axis=0), strict=True)}
    manifest = Manifest(
        kind=kind, classes=classes, mapping=dict(mapping),
        preprocessing=pre.to_dict(), metrics=metrics, snapshot=dict(snapshot or {}),
        params={"model": spec, "train": p.to_dict(), "seed": seed,
                "pretrained": fit.pretrained,
                "data": {"n": {s: int(len(data.index[s])) for s in SPLITS}, "soft_labels": data.given_soft
                         and p.soft_labels, "train_class_mass": counts},
                "torch": torch.__version__, "fingerprint": fingerprint},
    )
    cm = metrics["test"]["confusion_matrix"]
    with write_artifact(out, manifest, overwrite=overwrite) as tmp:
        _save_weights(fit.model, tmp / WEIGHTS)
        _write_json(tmp / "history.json", {"history": fit.history, "best_epoch": fit.best_epoch})
        _write_json(tmp / "predictions.json", {
            "split": "test", "index": test_idx.tolist(), "classes": classes,
            "given": data.hard[test_idx].tolist(), "probs": test_probs.astype(np.float64).tolist()})
        if cm is not None:
            _write_json(tmp / "confusion_matrix.json", cm)
            plot_confusion(cm["matrix"], classes, tmp / "confusion_matrix.png",
                           title=f"{kind} test split: accuracy {metrics['test']['accuracy']:.3f}"
                                 f" (majority {metrics['baseline']['accuracy']:.3f})")
    if ckdir is not None:  # the run is complete: its resume state is no longer needed
        for f in [ckdir / CHECKPOINT, ckdir / STUDIES, *ckdir.glob("train_state_n*.pt")]:
            f.unlink(missing_ok=True)
    tell(1.0, f"done: test accuracy {metrics['test']['accuracy']}, majority {metrics['baseline']['accuracy']}")
    return out


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=1) + "\n")


def _data_efficiency(prepared: torch.Tensor, data: _Data, classes: list[str], spec: dict[str, Any],
                     pre: Preprocessing, p: TrainParams, seed: int, device: torch.device, ckdir: Path | None,
                     fingerprint: str, part: Callable[[int, str], Callable[[float, str], None]],
                     should_stop: ShouldStop | None,
                     train_batch: Callable[[np.ndarray], torch.Tensor] | None = None) -> dict[str, Any]:
    """Train on the first n of one seeded shuffle of the training split (nested subsets), same
    validation and test splits, same recipe; accuracy on the test split per n."""
    train_idx, test_idx = data.index["train"], data.index["test"]
    order = train_idx[np.random.default_rng(seed).permutation(len(train_idx))]
    done: dict[str, Any] = {}
    store = ckdir / STUDIES if ckdir else None
    if store is not None and store.is_file():
        saved = json.loads(store.read_text())
        if saved.get("fingerprint") == fingerprint:
            done = saved.get("rows", {})
    rows = []
    fit_no = 0
    test_images = _take(data.images, test_idx)
    for n in p.data_efficiency or []:
        if n > len(train_idx):
            rows.append({"train_images": n, "accuracy": None, "test_size": int(len(test_idx)),
                         "skipped": f"only {len(train_idx)} training images"})
            continue
        fit_no += 1
        if str(n) not in done:
            sub_params = dataclasses.replace(p, data_efficiency=None, noise_robustness=None)
            fit = _fit(prepared, data.soft, order[:n], data.index["val"], spec, pre, sub_params, seed, device,
                       ckdir / f"train_state_n{n}.pt" if ckdir else None, fingerprint, part(fit_no, f"[{n} images] "),
                       should_stop, train_batch)
            clf = CNNClassifier(fit.model, pre, classes, device="cpu")
            probs = clf.predict(test_images) if len(test_idx) else np.zeros((0, len(classes)), np.float32)
            acc = evaluate(probs, data.hard[test_idx], classes)["accuracy"]
            done[str(n)] = {"train_images": n, "accuracy": acc, "test_size": int(len(test_idx)),
                            "epochs_run": fit.epochs_run}
            if store is not None:
                write_text_atomic(store, json.dumps({"fingerprint": fingerprint, "rows": done}))
        rows.append(done[str(n)])
    return {"rows": rows, "test_size": int(len(test_idx)), "subsets": "nested, one seeded shuffle of train"}


def _noise_robustness(clf: CNNClassifier, images: np.ndarray | list[np.ndarray], labels: np.ndarray,
                      p: TrainParams) -> dict[str, Any]:
    """Accuracy of this artifact's model on the test split with Gaussian noise added to the frames
    (scaled to [0, 1], clipped), before the usual preprocessing."""
    rows = []
    clean = None
    for sigma in p.noise_robustness or []:
        if len(labels) == 0:
            rows.append({"sigma": float(sigma), "accuracy": None, "delta": None})
            continue
        noisy = add_noise(images, float(sigma), seed=p.noise_seed)
        acc = float((clf.predict(noisy).argmax(axis=1) == labels).mean())
        if sigma == 0:
            clean = acc
        rows.append({"sigma": float(sigma), "accuracy": round(acc, 6)})
    if clean is None and len(labels):
        clean = float((clf.predict(images).argmax(axis=1) == labels).mean())
    for r in rows:
        r["delta"] = None if r["accuracy"] is None or clean is None else round(r["accuracy"] - clean, 6)
    return {"rows": rows, "seed": p.noise_seed, "test_size": int(len(labels)), "clean_accuracy": clean,
            "applied_to": "frames scaled to [0, 1] before preprocessing, clipped"}


def remove_checkpoints(checkpoint_dir: str | os.PathLike[str]) -> None:
    """Forget a run's resume state (for a job that is restarted from scratch)."""
    ck = Path(checkpoint_dir)
    if ck.is_dir():
        for f in [ck / CHECKPOINT, ck / STUDIES, *ck.glob("train_state_n*.pt")]:
            f.unlink(missing_ok=True)


__all__ = ["PRESETS", "Cancelled", "TrainParams", "TrainingError", "class_balance_weights", "prior_adjustment",
           "remove_checkpoints", "sample_weights", "train_classifier"]
