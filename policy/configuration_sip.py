"""SIPConfig: everything needed to rebuild a stochastic interpolant policy network.

Lives beside `modeling_sip.py` (lerobot's layout) and is stored as `config.json` in a checkpoint folder.
Horizons follow Diffusion Policy: the network sees `n_obs_steps` observations, predicts `horizon` actions
that start at the first observed step, and the controller executes `n_action_steps` of them starting at the
current (last observed) step, i.e. chunk indices [n_obs_steps - 1, n_obs_steps - 1 + n_action_steps).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from policy.vocab import INTERPOLANTS, OBS_TYPES, TARGETS

CONFIG_NAME = "config.json"
FORMAT_VERSION = 1



class SIPConfigError(ValueError):
    """A policy configuration (or its config.json) that cannot be used."""


def max_action_steps(horizon: int, n_obs_steps: int) -> int:
    """The most actions one call can execute: the chunk's indices from the current step to its end."""
    return horizon - n_obs_steps + 1


@dataclass
class SIPConfig:
    task: str = "pusht"
    obs_type: str = "state"
    state_dim: int = 18
    action_dim: int = 2
    # Horizons (Diffusion Policy's Push-T values).
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    # The stochastic interpolant.
    interpolant: str = "linear"
    target: str = "velocity"
    diffusion: str = "sbdm"  # w_t used by SDE sampling (policy.sip's choices)
    diffusion_scale: float = 1.0
    # Conditional 1-D U-Net.
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    n_groups: int = 8
    time_embed_dim: int = 128
    # The sinusoid sees t * time_scale: t stays a float in [0, 1], scaled so the fastest frequency still
    # resolves small differences in t (Diffusion Policy's integer steps 0..99 play the same role).
    time_scale: float = 1000.0
    cond_predict_scale: bool = True
    activation: str = "silu"  # "mish" (Diffusion Policy's) or "silu" (same shape, ~5x cheaper on CPU)
    # Low-dim observation encoder (MLP).
    state_hidden: int = 256
    state_feature_dim: int = 64
    # Image observation encoder (ResNet-18, GroupNorm, spatial softmax).
    image_size: int = 96
    crop_size: int = 84
    image_keypoints: int = 32
    image_feature_dim: int = 64
    use_state_with_image: bool = True  # also feed the low-dim state (e.g. the agent position) beside the image
    format_version: int = FORMAT_VERSION
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.down_dims = tuple(int(d) for d in self.down_dims)
        self.validate()

    def validate(self) -> None:
        def bad(name: str, why: str) -> SIPConfigError:
            return SIPConfigError(f"SIPConfig.{name}: {why}")

        if self.obs_type not in OBS_TYPES:
            raise bad("obs_type", f"{self.obs_type!r} is not one of {', '.join(OBS_TYPES)}")
        if self.interpolant not in INTERPOLANTS:
            raise bad("interpolant", f"{self.interpolant!r} is not one of {', '.join(INTERPOLANTS)}")
        if self.target not in TARGETS:
            raise bad("target", f"{self.target!r} is not one of {', '.join(TARGETS)}")
        for name in ("state_dim", "action_dim", "n_obs_steps", "horizon", "n_action_steps", "kernel_size",
                     "n_groups", "time_embed_dim", "state_hidden", "state_feature_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise bad(name, f"must be an integer >= 1, got {value!r}")
        if self.n_action_steps > max_action_steps(self.horizon, self.n_obs_steps):
            raise bad("n_action_steps", f"n_obs_steps - 1 + n_action_steps = "
                      f"{self.n_obs_steps - 1 + self.n_action_steps} exceeds horizon {self.horizon}")
        if not self.down_dims:
            raise bad("down_dims", "needs at least one level")
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor:
            raise bad("horizon", f"{self.horizon} must be divisible by 2^(levels-1) = {factor}")
        for d in self.down_dims:
            if d < 1 or d % self.n_groups:
                raise bad("down_dims", f"each width must be a positive multiple of n_groups={self.n_groups}, got {d}")
        if self.activation not in ("mish", "silu"):
            raise bad("activation", f"{self.activation!r} is not one of mish, silu")
        if self.time_embed_dim % 2:
            raise bad("time_embed_dim", "must be even (sin and cos halves)")
        if not self.time_scale > 0:
            raise bad("time_scale", f"must be > 0, got {self.time_scale}")
        if self.obs_type == "image" and not 8 <= self.crop_size <= self.image_size:
            raise bad("crop_size", f"must lie in [8, image_size={self.image_size}], got {self.crop_size}")
        if self.format_version != FORMAT_VERSION:
            raise bad("format_version", f"{self.format_version} is not supported (this code reads {FORMAT_VERSION})")

    # The executed actions are the chunk's indices [first_action, first_action + n_action_steps).
    @property
    def first_action(self) -> int:
        return self.n_obs_steps - 1

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["down_dims"] = list(self.down_dims)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> SIPConfig:
        if not isinstance(data, dict):
            raise SIPConfigError(f"{source}: expected a JSON object")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise SIPConfigError(f"{source}: unknown field(s) {', '.join(unknown)}")
        try:
            return cls(**data)
        except SIPConfigError as exc:
            raise SIPConfigError(f"{source}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise SIPConfigError(f"{source}: {exc}") from None

    def save(self, directory: str | Path) -> Path:
        path = Path(directory) / CONFIG_NAME
        path.write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")
        return path

    @classmethod
    def load(cls, directory: str | Path) -> SIPConfig:
        path = Path(directory) / CONFIG_NAME
        if not path.is_file():
            raise SIPConfigError(f"{path}: missing (not a policy checkpoint folder?)")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise SIPConfigError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
        return cls.from_dict(data, source=str(path))
