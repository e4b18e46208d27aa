"""Stochastic interpolants I_t = alpha_t x + sigma_t eps.

TIME CONVENTION (the only one in policy/sip): data at t = 0, noise at t = 1.

    I_t = alpha_t * x + sigma_t * eps,   x ~ data (an action chunk),  eps ~ N(0, I)
    alpha_0 = 1, sigma_0 = 0   (I_0 = x, exactly)
    alpha_1 = 0, sigma_1 = 1   (I_1 = eps; VP: alpha_1 = exp(-5.025) ~ 0.0066, see VP below)

Sampling integrates from t = 1 (noise) down to t = 0 (data).

Mapping the paper (DASIP, Sec. 3.1) onto this convention. The paper's text uses this convention
(alpha decreasing from alpha_0 = 1 to alpha_1 = 0), but its three formulas put the data at t = 1:
- Linear: paper alpha_t = t, sigma_t = 1 - t. Here (t -> 1 - t): alpha_t = 1 - t, sigma_t = t.
- GVP: paper alpha_t = sin(pi t / 2), sigma_t = cos(pi t / 2). Here (t -> 1 - t):
  alpha_t = cos(pi t / 2), sigma_t = sin(pi t / 2); alpha^2 + sigma^2 = 1.
- VP: paper alpha_t = sqrt(1 - exp(-int_0^t beta)), sigma_t = exp(-1/2 int_0^t beta). Read literally with
  data at t = 0 this swaps alpha and sigma (alpha_0 would be 0). We keep the standard DDPM orientation
  (beta small near the data): alpha_t = exp(-1/2 int_0^t beta_s ds), sigma_t = sqrt(1 - alpha_t^2),
  beta_t = beta_min + (beta_max - beta_min) t with beta_min = 0.1, beta_max = 20. The data end is exact
  (alpha_0 = 1, sigma_0 = 0); the noise end is not: alpha_1 = exp(-(0.1 + 19.9 / 2) / 2) = exp(-5.025)
  ~ 0.00657 and sigma_1 ~ 0.99998, so a sample started from N(0, I) at t = 1 starts from a marginal that is
  off by that much (as in DDPM). d_sigma is infinite at t = 0 (sigma ~ sqrt(beta_min t)).
- The paper's v-from-s formula has a typo: its first term reads (alpha_t / alpha_t) x; it is
  (d_alpha_t / alpha_t) x (see policy/sip/targets.py for the derivation).

Every method takes a float tensor t of any shape (float32 or float64) and returns a tensor of the same
shape and dtype; derivatives are analytic.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import torch

from policy.sip.errors import SIPError
from policy.vocab import INTERPOLANTS

Tensor = torch.Tensor


class Interpolant(ABC):
    """alpha_t, sigma_t and their time derivatives; data at t = 0, noise at t = 1."""

    name: str = ""
    # alpha at the noise end (t = 1): 0 for Linear and GVP; VP stops short of 0.
    alpha_at_noise_end: float = 0.0

    @abstractmethod
    def alpha(self, t: Tensor) -> Tensor: ...

    @abstractmethod
    def sigma(self, t: Tensor) -> Tensor: ...

    @abstractmethod
    def d_alpha(self, t: Tensor) -> Tensor: ...

    @abstractmethod
    def d_sigma(self, t: Tensor) -> Tensor: ...

    def det(self, t: Tensor) -> Tensor:
        """D_t = alpha_t d_sigma_t - sigma_t d_alpha_t (> 0): the determinant that every v <-> eps
        conversion divides by. Subclasses give it in closed form where the generic product is 0 * inf."""
        return self.alpha(t) * self.d_sigma(t) - self.sigma(t) * self.d_alpha(t)

    def coefficients(self, t: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(alpha, sigma, d_alpha, d_sigma) at t."""
        return self.alpha(t), self.sigma(t), self.d_alpha(t), self.d_sigma(t)

    def interpolate(self, x: Tensor, eps: Tensor, t: Tensor) -> Tensor:
        """I_t for data x and noise eps of shape (B, ...) and t of shape (B,)."""
        t = _check_batch_time(t, x)
        a, s = (_expand(c, x) for c in (self.alpha(t), self.sigma(t)))
        return a * x + s * eps

    def velocity(self, x: Tensor, eps: Tensor, t: Tensor) -> Tensor:
        """d/dt I_t = d_alpha x + d_sigma eps (the velocity training target)."""
        t = _check_batch_time(t, x)
        da, ds = (_expand(c, x) for c in (self.d_alpha(t), self.d_sigma(t)))
        return da * x + ds * eps

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Linear(Interpolant):
    """alpha_t = 1 - t, sigma_t = t (the paper's alpha = t with t -> 1 - t)."""

    name = "linear"

    def alpha(self, t: Tensor) -> Tensor:
        return 1.0 - t

    def sigma(self, t: Tensor) -> Tensor:
        return t.clone()

    def d_alpha(self, t: Tensor) -> Tensor:
        return torch.full_like(t, -1.0)

    def d_sigma(self, t: Tensor) -> Tensor:
        return torch.ones_like(t)

    def det(self, t: Tensor) -> Tensor:
        return torch.ones_like(t)


class GVP(Interpolant):
    """alpha_t = cos(pi t / 2), sigma_t = sin(pi t / 2) (variance preserving at every t)."""

    name = "gvp"

    def alpha(self, t: Tensor) -> Tensor:
        return torch.cos(0.5 * math.pi * t)

    def sigma(self, t: Tensor) -> Tensor:
        return torch.sin(0.5 * math.pi * t)

    def d_alpha(self, t: Tensor) -> Tensor:
        return -0.5 * math.pi * torch.sin(0.5 * math.pi * t)

    def d_sigma(self, t: Tensor) -> Tensor:
        return 0.5 * math.pi * torch.cos(0.5 * math.pi * t)

    def det(self, t: Tensor) -> Tensor:
        return torch.full_like(t, 0.5 * math.pi)


class VP(Interpolant):
    """DDPM's variance-preserving path with a linear beta schedule (beta small near the data)."""

    name = "vp"

    def __init__(self, beta_min: float = 0.1, beta_max: float = 20.0) -> None:
        if not (0.0 < beta_min <= beta_max):
            raise SIPError(f"VP needs 0 < beta_min <= beta_max, got beta_min={beta_min}, beta_max={beta_max}")
        self.beta_min = float(beta_min)
        self.beta_max = float(beta_max)
        self.alpha_at_noise_end = math.exp(-0.5 * (self.beta_min + 0.5 * (self.beta_max - self.beta_min)))

    def beta(self, t: Tensor) -> Tensor:
        return self.beta_min + (self.beta_max - self.beta_min) * t

    def integral_beta(self, t: Tensor) -> Tensor:
        """int_0^t beta_s ds."""
        return self.beta_min * t + 0.5 * (self.beta_max - self.beta_min) * t * t

    def alpha(self, t: Tensor) -> Tensor:
        return torch.exp(-0.5 * self.integral_beta(t))

    def sigma(self, t: Tensor) -> Tensor:
        # 1 - alpha^2 through expm1: keeps relative precision for small t, where sigma ~ sqrt(beta_min t).
        return torch.sqrt(-torch.expm1(-self.integral_beta(t)))

    def d_alpha(self, t: Tensor) -> Tensor:
        return -0.5 * self.beta(t) * self.alpha(t)

    def d_sigma(self, t: Tensor) -> Tensor:
        # From alpha^2 + sigma^2 = 1: d_sigma = -alpha d_alpha / sigma; infinite at t = 0.
        return 0.5 * self.beta(t) * self.alpha(t) ** 2 / self.sigma(t)

    def det(self, t: Tensor) -> Tensor:
        # alpha d_sigma - sigma d_alpha = alpha beta (alpha^2 + sigma^2) / (2 sigma) = alpha beta / (2 sigma).
        return 0.5 * self.beta(t) * self.alpha(t) / self.sigma(t)

    def __repr__(self) -> str:
        return f"VP(beta_min={self.beta_min}, beta_max={self.beta_max})"


def get_interpolant(spec: str | Interpolant) -> Interpolant:
    """An interpolant from its name (linear, vp, gvp) or the instance itself."""
    if isinstance(spec, Interpolant):
        return spec
    key = str(spec).strip().lower()
    if key == "linear":
        return Linear()
    if key == "vp":
        return VP()
    if key == "gvp":
        return GVP()
    raise SIPError(f"unknown interpolant {spec!r} (choose from {', '.join(INTERPOLANTS)})")


def _check_batch_time(t: Tensor | float, x: Tensor) -> Tensor:
    if not isinstance(t, Tensor):
        t = torch.full((x.shape[0],), float(t), dtype=x.dtype, device=x.device)
    if not t.is_floating_point():
        raise SIPError(f"t must be a float tensor (an integer t silently breaks the maths), got {t.dtype}")
    if t.ndim != 1 or t.shape[0] != x.shape[0]:
        raise SIPError(f"t must have shape (B,) = ({x.shape[0]},), got {tuple(t.shape)}")
    return t


def _expand(c: Tensor, x: Tensor) -> Tensor:
    """A (B,) coefficient viewed as (B, 1, ..., 1) to broadcast over x of shape (B, ...)."""
    return c.reshape(c.shape[0], *([1] * (x.ndim - 1))).to(x.dtype)
