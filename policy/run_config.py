"""The configurations of a policy's training run (policy.train.train) and closed-loop evaluation
(policy.evaluate.evaluate), beside the network's SIPConfig.

Pydantic models (policy.configs.Config): `dasip policy train` and `dasip policy eval` take their options
from them, the policy-train job's params are TrainConfig (plus the data they name), and the trainer and the
evaluation validate nothing else. No torch here: the web process validates a job's params with them.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import AliasChoices, BeforeValidator, Field, model_validator

from policy.configs import Config, ConfigError, FieldError
from policy.triple import TripleText
from policy.vocab import Interpolant, ObsType, Target, Task


class TrainingError(ConfigError):
    """Bad training arguments or an unusable resume state."""


NETWORK = ("down_dims", "kernel_size", "image_size", "crop_size")  # SIPConfig fields that are settings here


def _pair(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value  # JSON (a stored run) has lists


class TrainConfig(Config):
    """Everything a training run is set up with (the CLI's options, the policy-train job's params); stored in
    train_state.pt, so a resumed run continues with the same settings."""

    error = TrainingError

    interpolant: Interpolant = Field("linear", description="the stochastic interpolant")
    target: Target = Field("velocity", description="what the network predicts")
    obs_type: ObsType = Field("state", validation_alias=AliasChoices("obs_type", "obs"),
                              description="what the policy observes")
    epochs: int = Field(100, ge=1, le=100000, description="epochs (resuming: the total to reach)")
    batch_size: int = Field(256, ge=1, le=65536)
    lr: float = Field(1e-4, gt=0.0, le=1.0, description="AdamW's peak learning rate")
    weight_decay: float = Field(1e-6, ge=0.0, le=1.0)
    betas: Annotated[tuple[float, float], BeforeValidator(_pair)] = Field((0.95, 0.999), description="AdamW's betas")
    warmup_steps: int = Field(500, ge=0, description="linear warm-up steps before the cosine schedule")
    grad_clip: float = Field(1.0, gt=0.0, description="gradient norm clipping")
    ema_power: float = Field(0.75, gt=0.0, description="EMA warm-up power")
    ema_max: float = Field(0.9999, gt=0.0, le=1.0, description="EMA's largest decay")
    checkpoint_every: int = Field(50, ge=1, le=100000, description="epochs between resumable checkpoints")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    down_dims: list[Annotated[int, Field(ge=1, le=4096)]] | None = Field(
        None, min_length=1, max_length=8, description="U-Net widths (default 64,128,256)")
    kernel_size: int | None = Field(None, ge=1, le=31, description="U-Net kernel size (default 5)")
    image_size: int | None = Field(None, ge=8, le=1024, description="image side of the dataset (image obs)")
    crop_size: int | None = Field(None, ge=8, le=1024, description="random-crop side (image obs)")
    policy: dict[str, Any] = Field({}, json_schema_extra={"form": False},
                                   description="any other SIPConfig field to set (horizons, network sizes ...)")

    @model_validator(mode="after")
    def _named_once(self) -> TrainConfig:
        clash = [k for k in NETWORK if k in self.policy and getattr(self, k) is not None]
        if clash:
            raise FieldError("policy", f"{clash} given twice: as settings of their own and in policy")
        return self

    def network(self) -> dict[str, Any]:
        """The SIPConfig fields this run sets: `policy` plus the named network settings that are given."""
        return {**self.policy, **{k: getattr(self, k) for k in NETWORK if getattr(self, k) is not None}}

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


class EvaluationError(ConfigError):
    """Bad evaluation arguments (one line naming the problem)."""


class EvalConfig(Config):
    """Closed-loop rollouts of one checkpoint at one fixed triple (policy.evaluate.evaluate)."""

    error = EvaluationError

    env: Task = Field(description="the task (it must be the checkpoint's)")
    episodes: int = Field(50, ge=1, le=100000)
    seed: int = Field(100000, ge=0, le=2**31 - 1, description="first env seed (episode i uses seed + i)")
    # without :euler, Heun reads the learned velocity at t = 0, where it is worst (docs/sip.md)
    triple: TripleText = Field("10:heun:ode:euler", description="steps:solver:ode|sde[:none|euler|tweedie]; Heun "
                                                               "and RK4 on a learned velocity want the :euler last step")
    vector: int = Field(8, ge=1, le=1024, description="environments stepped together (one batched policy call)")
    inference_seed: int = Field(0, ge=0, le=2**31 - 1, validation_alias=AliasChoices("inference_seed", "sample_seed"),
                                description="seed of the sampler's noise")
    max_steps: int | None = Field(None, ge=1, le=100000, description="episode step limit (default: the task's)")
    action_steps: int | None = Field(None, ge=1, le=64, description="actions executed per policy call (default: "
                                                                    "the checkpoint's n_action_steps)")
    video_size: int = Field(256, ge=16, le=1024, description="side of the episode videos")
