"""Training parameters of the CNN and ResNet-18 classifiers (classifiers.training), their presets and bounds.

One pydantic model, `TrainParams`: `train_classifier` takes it (or a mapping of its fields), the app's
train-cnn / train-resnet18 job params extend it (so its fields are the job's fields and its JSON schema draws the
new-job form) and the manifest stores it. Outside classifiers.training because that package imports torch,
which a web process checking a job's parameters need not load.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, get_args

from pydantic import AfterValidator, BeforeValidator, Field, model_validator

from classifiers.config import Params, study
from classifiers.evaluation import PAPER_NOISE_SIGMAS, PAPER_TRAIN_SIZES

Monitor = Literal["val_loss", "val_accuracy", "val_balanced_accuracy"]
Preset = Literal["default", "paper"]
# Named starting points (``params={"preset": NAME, ...}``); measured in bench/classifier_study.py, see
# docs/classifiers.md. "paper": the appendix's recipe as written, both balancing corrections at once.
PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "paper": {"balanced_sampling": True, "class_weighting": True, "equalize": True, "image_size": None},
}
assert tuple(PRESETS) == get_args(Preset), "Preset names the presets"
COMMITTEE_MAX = 8


class TrainingError(ValueError):
    """Bad input to training; the message names the argument or parameter and the problem."""


def _preset(value: Any) -> Any:
    if value is not None and value not in PRESETS:
        raise ValueError(f"unknown preset {value!r} (known: {', '.join(PRESETS)})")
    return value


def _listed(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _jitter(value: list[float]) -> list[float]:
    if value[3] > 0.5:
        raise ValueError(f"must be [brightness, contrast, saturation, hue], each >= 0, hue <= 0.5, got {value!r}")
    return value


Jitter = Annotated[list[Annotated[float, Field(ge=0.0)]], BeforeValidator(_listed), AfterValidator(_jitter)]


class TrainParams(Params):
    """Training parameters; defaults follow the paper's appendix table where it gives one, except that class
    balance is corrected once (sampling), not twice (sampling and loss weights): see ``PRESETS["paper"]`` and
    docs/classifiers.md. ``preset: NAME`` starts from a named preset; fields given beside it win."""

    error = TrainingError

    preset: Annotated[Preset | None, BeforeValidator(_preset)] = Field(
        None, description="a named starting point: paper sets balanced_sampling and class_weighting both on")
    image_size: int | None = Field(None, ge=8, le=1024, description="input side (default 32 for the CNN, 96 for "
                                                                    "ResNet-18)")
    epochs: int = Field(100, ge=1, le=10000)
    patience: int = Field(15, ge=0, le=10000, description="early stopping; the best epoch's weights are kept")
    monitor: Monitor = Field("val_loss", description="what early stopping watches")
    batch_size: int = Field(64, ge=2, le=4096)
    lr: float = Field(1e-3, gt=0.0, le=10.0, description="Adam's learning rate")
    weight_decay: float = Field(0.0, ge=0.0, le=1.0)
    dropout: float | None = Field(None, ge=0.0, lt=1.0, description="default 0.5 for the CNN (the paper), none for "
                                                                    "ResNet-18 (torchvision's head)")
    balanced_sampling: bool = Field(True, description="draw samples with weight n / (n_classes x class_count)")
    # together with the sampling it corrects the imbalance twice (rare classes end up over-predicted)
    class_weighting: bool = Field(False, description="the same inverse-frequency weights on each class's loss term")
    soft_labels: bool = Field(True, description="train against the vote distribution; false: its argmax")
    # logit adjustment: log(training prior) - log(prior the balancing trained under) added to the output bias, so
    # argmax answers for the data's label frequencies; validation (early stopping) scores the adjusted outputs
    prior_correction: bool = Field(False, description="undo the balancing at the end (logit adjustment); no "
                                                      "effect without balancing")
    augment: bool = True
    flip: bool = Field(True, description="horizontal, p = 0.5")
    rotation: float = Field(15.0, ge=0.0, le=180.0, description="degrees, uniform in [-r, r]")
    color_jitter: Jitter = Field([0.2, 0.2, 0.2, 0.0], min_length=4, max_length=4,
                                 description="brightness, contrast, saturation, hue (hue <= 0.5)")
    equalize: bool = Field(True, description="histogram equalisation per image and channel")
    # on the stored frame BEFORE resizing and equalisation, where the noise study puts its noise (equalisation
    # stretches a flat background's noise over the whole range)
    noise_augment: float = Field(0.0, ge=0.0, le=1.0, description="sensor-noise augmentation: half the training "
                                 "images get N(0, sigma^2), sigma uniform in [0, noise_augment]; 0: off (the paper)")
    normalize: bool = Field(True, description="per-channel mean/std of the training split; false: 0.5 and 0.5")
    pretrained_weights: str | None = Field(None, min_length=1, description="resnet18 only: a local torchvision "
                                                                           "state dict file")
    data_efficiency: study(int, 2, paper=PAPER_TRAIN_SIZES) = Field(  # type: ignore[valid-type]
        None, description="also train on 100, 200, 300, 500, 2000 images (true) or the sizes given")
    noise_robustness: study(float, 0, paper=PAPER_NOISE_SIGMAS) = Field(  # type: ignore[valid-type]
        None, description="also test with Gaussian noise sigma 0, 0.05, 0.15, 0.30, 2.0 (true) or the sigmas given")
    noise_seed: int = Field(42, ge=0, le=2**31 - 1)
    # query by committee (active learning): the artifact's own network on the training split and committee - 1
    # more (seeds seed + 1, ..., each on a bootstrap sample of the split), stored beside its weights; their
    # disagreement ranks frames (classifiers.uncertainty.disagreement)
    committee: int = Field(1, ge=1, le=COMMITTEE_MAX, description="networks in all for query by committee; 1: the "
                                                                   "network alone")
    latency_runs: int = Field(200, ge=0, le=100000, description="repetitions of the latency measurement")
    device: str = Field("auto", pattern=r"^(auto|cpu|cuda(:\d+)?)$", description="auto: cuda when available")
    check_every: int = Field(5, ge=1, le=100000, description="batches between should_stop() calls")

    @model_validator(mode="before")
    @classmethod
    def _from_preset(cls, data: Any) -> Any:
        """A known preset's fields first, the fields given beside it over them."""
        if isinstance(data, dict) and data.get("preset") in PRESETS:
            return {**PRESETS[data["preset"]], **data}
        return data
