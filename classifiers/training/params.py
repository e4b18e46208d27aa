"""Training parameters of the CNN and ResNet-18 classifiers, their presets and their checks."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from classifiers.evaluation import PAPER_NOISE_SIGMAS, PAPER_TRAIN_SIZES

MONITORS = ("val_loss", "val_accuracy", "val_balanced_accuracy")
# Named starting points (``params={"preset": NAME, ...}``); measured in bench/classifier_study.py, see
# docs/classifiers.md. "paper": the appendix's recipe as written, both balancing corrections at once.
PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "paper": {"balanced_sampling": True, "class_weighting": True, "equalize": True, "image_size": None},
}
COMMITTEE_MAX = 8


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
    # query by committee (active learning): this many networks in all, the artifact's own on the training split
    # and committee - 1 more (seeds seed + 1, ..., each on a bootstrap sample of the split) stored beside its
    # weights, whose disagreement ranks frames (classifiers.uncertainty.disagreement); 1: the network alone
    committee: int = 1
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
        need(is_int(self.committee) and 1 <= self.committee <= COMMITTEE_MAX, "committee",
             f"must be an integer from 1 (no committee) to {COMMITTEE_MAX}")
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


