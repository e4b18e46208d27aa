"""The diffusion coefficient w_t of the reverse-time SDE (paper eq. revSDE, data at t = 0):

    dX_t = [v(X_t, t) - w_t / 2 * s(X_t, t)] dt + sqrt(w_t) dW-bar_t,   X_1 = eps, integrated t: 1 -> 0.

For every w_t >= 0 the SDE has the interpolant's marginals; w_t can be chosen after training. Choices:
- constant: w_t = scale.
- sigma:    w_t = scale * sigma_t (vanishes at the data end).
- sbdm:     w_t = scale * 2 sigma_t (d_sigma_t - sigma_t d_alpha_t / alpha_t) = scale * 2 sigma_t D_t / alpha_t,
  the score-based diffusion model's choice: with scale 1 the forward SDE drift v + w/2 s becomes
  (d_alpha / alpha) x, independent of the data; for VP w_t = beta_t, i.e. the DDPM reverse SDE.

With the noise estimate e = -sigma s the drift is v + k_t e, k_t = w_t / (2 sigma_t), given in closed form so that
no 0/0 appears: constant k = scale / (2 sigma) (infinite at t = 0), sigma k = scale / 2, sbdm k = scale * D / alpha
(infinite at t = 1 for Linear and GVP, where alpha_1 = 0). Scale 0 gives w = k = 0 everywhere.

The samplers integrate the part of the drift that is linear in x exactly (policy/sip/exponential.py); all they
need from w is its decay integral  int w_u / (2 sigma_u^2) du  between two times (`decay`): the SDE keeps a
fraction exp(-decay) in [0, 1] of the noise estimate, which stays bounded where w and k do not.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from policy.sip.errors import SIPError
from policy.sip.interpolants import GVP, Interpolant, Linear, get_interpolant

Tensor = torch.Tensor

DIFFUSIONS: tuple[str, ...] = ("constant", "sigma", "sbdm")

# Gauss-Legendre rule (in log t, per gap between the times asked for) for the decay integral of interpolants
# without a closed form (VP, custom ones).
_GL_NODES, _GL_WEIGHTS = (torch.from_numpy(a) for a in np.polynomial.legendre.leggauss(8))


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
        if self.kind == "constant" or self.scale == 0.0:
            return torch.full_like(t, self.scale)
        sigma = interp.sigma(t)
        if self.kind == "sigma":
            return self.scale * sigma
        return self.scale * 2.0 * sigma * interp.det(t) / interp.alpha(t)

    def k(self, interpolant: str | Interpolant, t: Tensor) -> Tensor:
        """k_t = w_t / (2 sigma_t), the factor of the noise estimate in the SDE drift v + k e."""
        interp = get_interpolant(interpolant)
        if self.scale == 0.0:  # not 0 * inf at a singular end
            return torch.zeros_like(t)
        if self.kind == "constant":
            return 0.5 * self.scale / interp.sigma(t)
        if self.kind == "sigma":
            return torch.full_like(t, 0.5 * self.scale)
        return self.scale * interp.det(t) / interp.alpha(t)

    def decay(self, interpolant: str | Interpolant, t_lo: Tensor, t_hi: Tensor) -> Tensor:
        """int_{t_lo}^{t_hi} w_u / (2 sigma_u^2) du (float64, broadcast), for 0 <= t_lo <= t_hi <= 1; may be inf.

        exp(-decay) is how much of the noise estimate the reverse SDE keeps between the two times. Closed forms:
        sbdm scale * [log(sigma / alpha)] for every interpolant (inf at t = 1 where alpha_1 = 0);
        Linear: constant scale / 2 [-1 / t], sigma scale / 2 [log t]; GVP: constant -scale / pi [cot(pi t / 2)],
        sigma scale / pi [log tan(pi t / 4)]. Otherwise (VP, custom interpolants) 8-point Gauss-Legendre in log t
        between consecutive times asked for, summed; inf where t_lo = 0 (the sampler multiplies that value by
        sigma_0 = 0).
        """
        interp = get_interpolant(interpolant)
        lo, hi = torch.broadcast_tensors(t_lo.to(torch.float64), t_hi.to(torch.float64))
        if self.scale == 0.0:
            return torch.zeros_like(lo)
        anti = self._antiderivative(interp)
        if anti is not None:
            out = anti(hi) - anti(lo)
            # inf - inf: an empty interval at a singular end (0), otherwise a divergent integral (inf)
            out = torch.where(lo == hi, torch.zeros_like(out), out)
            return torch.where(torch.isnan(out), torch.full_like(out, math.inf), out)
        # One cumulative integral over every time asked for (sorted), each gap by Gauss-Legendre in log t.
        pos = lo > 0
        pts = torch.unique(torch.cat([lo[pos], hi[pos]]))  # sorted
        out = torch.zeros_like(lo)
        if pts.numel() > 1:
            a, b = torch.log(pts[:-1]), torch.log(pts[1:])
            mid, half = 0.5 * (a + b), 0.5 * (b - a)
            u = torch.exp(mid[:, None] + half[:, None] * _GL_NODES)
            f = self.w(interp, u) / (2.0 * interp.sigma(u) ** 2) * u
            cum = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum((f * _GL_WEIGHTS).sum(1) * half, 0)])
            safe_lo = torch.where(pos, lo, pts[0])
            out = cum[torch.searchsorted(pts, hi)] - cum[torch.searchsorted(pts, safe_lo)]
        out = torch.where(pos, out, torch.full_like(out, math.inf))
        return torch.where(lo == hi, torch.zeros_like(out), out)

    def _antiderivative(self, interp: Interpolant) -> Callable[[Tensor], Tensor] | None:
        """A closed-form antiderivative of w / (2 sigma^2) in t, where one is known."""
        c = self.scale
        if self.kind == "sbdm":  # w / (2 sigma^2) = scale D / (alpha sigma) = scale d/dt log(sigma / alpha)
            return lambda t: c * (torch.log(interp.sigma(t)) - torch.log(interp.alpha(t)))
        if type(interp) is Linear:
            if self.kind == "constant":
                return lambda t: -0.5 * c / t
            return lambda t: 0.5 * c * torch.log(t)
        if type(interp) is GVP:
            if self.kind == "constant":
                return lambda t: -(c / math.pi) / torch.tan(0.5 * math.pi * t)
            return lambda t: (c / math.pi) * torch.log(torch.tan(0.25 * math.pi * t))
        return None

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
