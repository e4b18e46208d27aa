"""Closed-form fields of Gaussian and Gaussian-mixture data under any interpolant (the exact answers).

Data x* ~ sum_k w_k N(mu_k, diag(c_k^2)) in D dimensions. Under I_t = alpha x* + sigma eps every component
stays Gaussian: N(alpha mu_k, alpha^2 c_k^2 + sigma^2) and, given I_t = x and component k,
    E[x* | x, k]  = mu_k + alpha c_k^2 (x - alpha mu_k) / S_k^2,   S_k^2 = alpha^2 c_k^2 + sigma^2
    E[eps | x, k] = sigma (x - alpha mu_k) / S_k^2
with posterior component weights r_k(x). The velocity is d_alpha E[x*|x] + d_sigma E[eps|x] (its definition),
the score -sum_k r_k (x - alpha mu_k) / S_k^2: each quantity is written from the posterior directly, never
through policy.sip's conversions, so the tests check those conversions against independent answers.
The probability-flow map is known too: affine for one Gaussian, the quantile map F_t1^-1(F_t0(x)) in 1-D.
`sample_marginal` draws exact samples of I_t (any dimension), for laws no quadrature here gives.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from policy.sip import Interpolant, get_interpolant

Tensor = torch.Tensor
T64 = torch.float64


class Mixture:
    def __init__(self, weights: list[float], means: list[list[float]], stds: list[list[float]]) -> None:
        self.w = torch.tensor(weights, dtype=torch.float64)
        self.mu = torch.tensor(means, dtype=torch.float64)  # (K, D)
        self.c = torch.tensor(stds, dtype=torch.float64)  # (K, D)
        assert self.mu.shape == self.c.shape and self.w.shape[0] == self.mu.shape[0]
        assert abs(float(self.w.sum()) - 1.0) < 1e-12
        self._cache: dict[tuple[str, float], tuple[float, float, float, float]] = {}

    @property
    def dim(self) -> int:
        return self.mu.shape[1]

    @property
    def mean(self) -> Tensor:
        return (self.w[:, None] * self.mu).sum(0)

    @property
    def var(self) -> Tensor:
        second = (self.w[:, None] * (self.c**2 + self.mu**2)).sum(0)
        return second - self.mean**2

    def field(self, interp: str | Interpolant, quantity: str, x: Tensor, t: Tensor) -> Tensor:
        """velocity, score, noise or data at (x (B, D), t (B,)), in x's dtype."""
        interp = get_interpolant(interp)
        x64, t64 = x.to(T64), t.to(T64)
        a: float | Tensor
        if bool((t64 == t64[0]).all()):  # a sampler's call: one time for the batch, scalars are cheaper
            a, s, da, ds = self._scalars(interp, float(t64[0]))
        else:
            a, s, da, ds = (c[:, None, None] for c in interp.coefficients(t64))  # (B, 1, 1)
        m = a * self.mu[None]  # (B, K, D)
        # a point mass (c = 0) at t = 0 has S = 0: its posterior is the point, E[eps | x] = 0
        s2 = torch.clamp_min(a**2 * self.c[None] ** 2 + s**2, torch.finfo(T64).tiny)
        diff = x64[:, None, :] - m
        if self.w.shape[0] == 1:
            r: float | Tensor = 1.0
            diff = torch.where(s2 > torch.finfo(T64).tiny, diff, torch.zeros_like(diff))
        else:  # posterior component weights (B, K, 1)
            logp = -0.5 * (diff**2 / s2 + torch.log(2 * math.pi * s2)).sum(-1) + torch.log(self.w)[None]
            r = torch.softmax(logp, dim=1)[:, :, None]
        if quantity == "score":
            out = -(r * (diff / s2)).sum(1)
        else:
            eps = (r * (s * diff / s2)).sum(1)
            x0 = (r * (self.mu[None] + a * self.c[None] ** 2 * diff / s2)).sum(1)
            if quantity == "noise":
                out = eps
            elif quantity == "data":
                out = x0
            else:
                assert quantity == "velocity", quantity
                if isinstance(da, Tensor):
                    da, ds = da[:, 0], ds[:, 0]
                out = da * x0 + ds * eps
        return out.to(x.dtype)

    def _scalars(self, interp: Interpolant, t: float) -> tuple[float, float, float, float]:
        key = (repr(interp), t)
        if key not in self._cache:
            coeffs = interp.coefficients(torch.tensor([t], dtype=T64))
            self._cache[key] = (float(coeffs[0]), float(coeffs[1]), float(coeffs[2]), float(coeffs[3]))
        return self._cache[key]

    def model(self, interp: str | Interpolant, target: str) -> CountingModel:
        return CountingModel(lambda x, t, cond: self.field(interp, target, x, t))

    # --- exact laws -------------------------------------------------------------------------------
    def marginal(self, interp: str | Interpolant, t: float) -> tuple[Tensor, Tensor]:
        """(means (K, D), stds (K, D)) of the components of I_t."""
        interp = get_interpolant(interp)
        tt = torch.tensor([t], dtype=torch.float64)
        a, s = float(interp.alpha(tt)), float(interp.sigma(tt))
        return a * self.mu, torch.sqrt(a**2 * self.c**2 + s**2)

    def flow(self, interp: str | Interpolant, x: Tensor, t0: float, t1: float) -> Tensor:
        """The probability-flow ODE's exact map from time t0 to t1 (one Gaussian, or any 1-D mixture)."""
        m0, s0 = self.marginal(interp, t0)
        m1, s1 = self.marginal(interp, t1)
        x64 = x.to(torch.float64)
        if self.mu.shape[0] == 1:
            return m1[0] + s1[0] / s0[0] * (x64 - m0[0])
        assert self.dim == 1, "the quantile map is exact in 1-D only"
        u = self._cdf(x64[:, 0], m0[:, 0], s0[:, 0])
        return self._quantile(u, m1[:, 0], s1[:, 0])[:, None]

    def _cdf(self, x: Tensor, m: Tensor, s: Tensor) -> Tensor:
        return (self.w[None] * torch.special.ndtr((x[:, None] - m[None]) / s[None])).sum(1)

    def _quantile(self, u: Tensor, m: Tensor, s: Tensor) -> Tensor:
        lo = torch.full_like(u, -50.0)
        hi = torch.full_like(u, 50.0)
        for _ in range(200):  # bisection to float64 resolution
            mid = 0.5 * (lo + hi)
            below = self._cdf(mid, m, s) < u
            lo = torch.where(below, mid, lo)
            hi = torch.where(below, hi, mid)
        return 0.5 * (lo + hi)

    def sample_marginal(self, interp: str | Interpolant, t: float, n: int, generator: torch.Generator) -> Tensor:
        """n exact draws of I_t = alpha x* + sigma eps, shape (n, D)."""
        m, s = self.marginal(interp, t)
        k = torch.multinomial(self.w, n, replacement=True, generator=generator)
        z = torch.randn(n, self.dim, generator=generator, dtype=T64)
        return m[k] + s[k] * z

    def moments_after(
        self, interp: str | Interpolant, t: float, fn: Callable[[Tensor, Tensor], Tensor] | None = None
    ) -> tuple[Tensor, Tensor]:
        """Mean and variance of fn(X, t) for X ~ I_t (1-D), by quadrature on a fine grid."""
        assert self.dim == 1
        m, s = self.marginal(interp, t)
        grid = torch.linspace(-12.0, 12.0, 48001, dtype=torch.float64)
        dens = (self.w[None] * torch.exp(-0.5 * ((grid[:, None] - m[:, 0]) / s[:, 0]) ** 2) / s[:, 0]).sum(1)
        dens = dens / dens.sum()
        y = (
            grid
            if fn is None
            else fn(grid[:, None], torch.full((grid.shape[0],), t, dtype=torch.float64))[:, 0]
        )
        mean = (dens * y).sum()
        return mean, (dens * (y - mean) ** 2).sum()


class CountingModel:
    """model(x, t, cond) that counts its calls and checks what the samplers pass it."""

    def __init__(self, fn: Callable[[Tensor, Tensor, object], Tensor]) -> None:
        self.fn = fn
        self.calls = 0
        self.times: list[Tensor] = []

    def __call__(self, x: Tensor, t: Tensor, cond: object = None) -> Tensor:
        assert t.is_floating_point() and t.dtype == x.dtype, (t.dtype, x.dtype)
        assert t.shape == (x.shape[0],), (t.shape, x.shape)
        self.calls += 1
        self.times.append(t[0].detach().clone())
        return self.fn(x, t, cond)


GAUSSIAN = Mixture([1.0], [[1.0, -0.5]], [[0.5, 0.8]])
GAUSSIAN_1D = Mixture([1.0], [[1.0]], [[0.5]])
WIDE_1D = Mixture([1.0], [[-0.7]], [[2.0]])  # the SDE issue's example
MIXTURE_1D = Mixture([0.3, 0.7], [[-1.0], [1.5]], [[0.3], [0.5]])
MIXTURE_2D = Mixture([0.5, 0.2, 0.3], [[-1.0, 0.5], [1.0, 1.0], [0.5, -1.0]], [[0.4, 0.3], [0.3, 0.6], [0.5, 0.4]])
POINT_2D = Mixture([1.0], [[0.6, -0.4]], [[0.0, 0.0]])  # every data estimate is exact: E[x* | x] = (0.6, -0.4)
