"""The diffusion coefficient w_t of the reverse-time SDE (paper eq. revSDE, data at t = 0):

    dX_t = [v(X_t, t) - w_t / 2 * s(X_t, t)] dt + sqrt(w_t) dW-bar_t,   X_1 = eps, integrated t: 1 -> 0.

For every w_t >= 0 the SDE has the interpolant's marginals; w_t can be chosen after training. Choices:
- constant: w_t = scale.
- sigma:    w_t = scale * sigma_t (vanishes at the data end).
- sbdm:     w_t = scale * 2 sigma_t (d_sigma_t - sigma_t d_alpha_t / alpha_t) = scale * 2 sigma_t D_t / alpha_t,
  the score-based diffusion model's choice: with scale 1 the forward SDE drift v + w/2 s becomes
  (d_alpha / alpha) x, independent of the data; for VP w_t = beta_t, i.e. the DDPM reverse SDE.

The samplers write the drift with the noise estimate e = -sigma s:  v - w/2 s = v + k_t e, k_t = w_t / (2 sigma_t).
k_t is given here in closed form so that no 0/0 appears: constant k = scale / (2 sigma) (infinite at t = 0),
sigma k = scale / 2, sbdm k = scale * D / alpha (infinite at t = 1 for Linear and GVP, where alpha_1 = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from policy.sip.errors import SIPError
from policy.sip.interpolants import Interpolant, get_interpolant

Tensor = torch.Tensor

DIFFUSIONS: tuple[str, ...] = ("constant", "sigma", "sbdm")


@dataclass(frozen=True)
class Diffusion:
    kind: str = "sbdm"
    scale: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in DIFFUSIONS:
            raise SIPError(f"unknown diffusion {self.kind!r} (choose from {', '.join(DIFFUSIONS)})")
        scale = float(self.scale)
        if not scale >= 0.0 or scale == float("inf"):
            raise SIPError(f"diffusion scale must be a finite number >= 0, got {self.scale!r}")
        object.__setattr__(self, "scale", scale)

    @classmethod
    def parse(cls, spec: str | Diffusion | None, scale: float | None = None) -> Diffusion:
        """'sbdm', 'sigma:0.5', a Diffusion, or None (sbdm, scale 1). `scale` overrides the string's."""
        if spec is None:
            return cls() if scale is None else cls("sbdm", scale)
        if isinstance(spec, Diffusion):
            return spec if scale is None else cls(spec.kind, scale)
        if not isinstance(spec, str):
            raise SIPError(f"a diffusion is a string like 'sbdm' or 'sigma:0.5', got {spec!r}")
        kind, _, rest = spec.strip().lower().partition(":")
        value = 1.0
        if rest:
            try:
                value = float(rest)
            except ValueError:
                raise SIPError(f"bad diffusion {spec!r}: scale {rest!r} is not a number") from None
        return cls(kind, value if scale is None else scale)

    def w(self, interpolant: str | Interpolant, t: Tensor) -> Tensor:
        """w_t, the variance rate of the Brownian increment."""
        interp = get_interpolant(interpolant)
        if self.kind == "constant":
            return torch.full_like(t, self.scale)
        sigma = interp.sigma(t)
        if self.kind == "sigma":
            return self.scale * sigma
        return self.scale * 2.0 * sigma * interp.det(t) / interp.alpha(t)

    def k(self, interpolant: str | Interpolant, t: Tensor) -> Tensor:
        """k_t = w_t / (2 sigma_t), the factor of the noise estimate in the SDE drift v + k e."""
        interp = get_interpolant(interpolant)
        if self.kind == "constant":
            return 0.5 * self.scale / interp.sigma(t)
        if self.kind == "sigma":
            return torch.full_like(t, 0.5 * self.scale)
        return self.scale * interp.det(t) / interp.alpha(t)

    def singular_at_noise_end(self, interpolant: str | Interpolant) -> bool:
        """True where w (and k) is infinite at t = 1."""
        return (
            self.kind == "sbdm" and self.scale > 0 and get_interpolant(interpolant).alpha_at_noise_end == 0.0
        )

    def singular_at_data_end(self) -> bool:
        """True where k is infinite at t = 0 (sigma_0 = 0)."""
        return self.kind == "constant" and self.scale > 0

    def __str__(self) -> str:
        return f"{self.kind}:{self.scale:g}"
