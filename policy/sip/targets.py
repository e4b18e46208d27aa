"""Prediction targets (velocity, score, noise), the conversions between them, and their training losses.

With I_t = alpha x + sigma eps (policy/sip/interpolants.py; data at t = 0) and E[.] = E[. | I_t = x]:
    velocity  v = E[d_alpha x* + d_sigma eps]          (paper eq. vel)
    noise     e = E[eps]
    score     s = -e / sigma                           (Stein's relation, paper eq. score:stein)
    data      x0 = E[x*] = (x - sigma e) / alpha        (from x = E[I_t] = alpha E[x*] + sigma E[eps])
Solving the 2x2 system [alpha sigma; d_alpha d_sigma] [x0; e] = [x; v], with D = alpha d_sigma - sigma d_alpha:
    e  = (alpha v - d_alpha x) / D          x0 = (d_sigma x - sigma v) / D
    v  = (d_alpha x + D e) / alpha = (d_alpha / alpha) x - (sigma D / alpha) s
The last form is the paper's v-from-s formula with its typo fixed ((d_alpha / alpha) x, not (alpha / alpha) x):
sigma (d_alpha sigma - alpha d_sigma) / alpha = -sigma D / alpha.

Every conversion is affine in the network output: quantity = c_out * output + c_x * x with scalars that
depend on t only. The samplers precompute these pairs on their time grid (one network call per drift
evaluation, no second call for s), and `convert` applies them to tensors. Singular ends: 1/alpha at t = 1
(Linear, GVP: from noise or score to velocity or data), 1/sigma at t = 0 (to score), and for VP D = inf at
t = 0. Coefficients are computed in float64 and cast to the tensors' dtype.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from policy.sip.errors import SIPError
from policy.sip.interpolants import Interpolant, _check_batch_time, _expand, get_interpolant
from policy.vocab import TARGETS

Tensor = torch.Tensor

QUANTITIES: tuple[str, ...] = (*TARGETS, "data")

# Training times avoid the singular ends (see train_time_range).
TRAIN_EPS = 1e-3


def check_target(target: str) -> str:
    key = str(target).strip().lower()
    if key not in TARGETS:
        raise SIPError(f"unknown target {target!r} (choose from {', '.join(TARGETS)})")
    return key


def conversion(
    interpolant: str | Interpolant, target: str, quantity: str, t: Tensor
) -> tuple[Tensor, Tensor]:
    """(c_out, c_x) with quantity = c_out * network_output + c_x * x at times t (float64 advised).

    `target` is what the network predicts; `quantity` is one of velocity, score, noise, data.
    """
    interp = get_interpolant(interpolant)
    target = check_target(target)
    if quantity not in QUANTITIES:
        raise SIPError(f"unknown quantity {quantity!r} (choose from {', '.join(QUANTITIES)})")
    a, s, da, ds = interp.coefficients(t)
    det = interp.det(t)
    one, zero = torch.ones_like(t), torch.zeros_like(t)
    if target == quantity:
        return one, zero
    # First express the noise e = e_out * output + e_x * x, then everything from e (or v directly).
    if target == "velocity":
        if quantity == "data":
            return -s / det, ds / det
        e_out, e_x = a / det, -da / det
    elif target == "noise":
        e_out, e_x = one, zero
    else:  # score
        e_out, e_x = -s, zero
    if quantity == "noise":
        return e_out, e_x
    if quantity == "score":
        return -e_out / s, -e_x / s
    if quantity == "velocity":  # v = (d_alpha x + D e) / alpha
        return det * e_out / a, (da + det * e_x) / a
    # data: x0 = (x - sigma e) / alpha
    return -s * e_out / a, (1.0 - s * e_x) / a


def convert(
    output: Tensor, x: Tensor, t: Tensor, interpolant: str | Interpolant, target: str, quantity: str
) -> Tensor:
    """Turn a network's prediction of `target` at (x, t) into `quantity` (velocity, score, noise, data).

    output and x have shape (B, ...); t has shape (B,).
    """
    t = _check_batch_time(t, x)
    c_out, c_x = conversion(interpolant, target, quantity, t.to(torch.float64))
    return _expand(c_out, x) * output + _expand(c_x, x) * x


def train_time_range(interpolant: str | Interpolant, target: str) -> tuple[float, float]:
    """The interval training times are drawn from, per (interpolant, target).

    - Linear / GVP, velocity: [0, 1]; the target d_alpha x + d_sigma eps is bounded on the whole interval.
    - Linear / GVP, noise and score: [1e-3, 1]; at t = 0 the noise cannot be inferred from I_0 = x.
    - VP, every target: [1e-3, 1]; d_sigma ~ 1 / sqrt(t) makes the velocity target blow up at t = 0 and
      the noise is not identifiable there.
    The sampling grids (policy/sip/samplers.py) stay inside these ranges.
    """
    interp = get_interpolant(interpolant)
    target = check_target(target)
    if interp.name in ("linear", "gvp") and target == "velocity":
        return 0.0, 1.0
    return TRAIN_EPS, 1.0


def sample_train_times(
    n: int,
    interpolant: str | Interpolant,
    target: str,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """n training times, uniform on train_time_range(interpolant, target)."""
    lo, hi = train_time_range(interpolant, target)
    u = torch.rand(n, generator=generator, device=device, dtype=dtype)
    return lo + (hi - lo) * u


@dataclass
class TrainingExample:
    t: Tensor  # (B,)
    eps: Tensor  # like x
    x_t: Tensor  # the network input
    target: Tensor  # what an unweighted regression would aim at (score: -eps / sigma, for logging only)


def training_example(
    x: Tensor,
    interpolant: str | Interpolant,
    target: str,
    *,
    generator: torch.Generator | None = None,
    t: Tensor | None = None,
    eps: Tensor | None = None,
) -> TrainingExample:
    """Draw t and eps for a batch of clean data x (B, ...) and build the network input I_t."""
    interp = get_interpolant(interpolant)
    target = check_target(target)
    if t is None:
        t = sample_train_times(
            x.shape[0], interp, target, generator=generator, device=x.device, dtype=x.dtype
        )
    t = _check_batch_time(t, x)
    if eps is None:
        eps = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
    x_t = interp.interpolate(x, eps, t)
    if target == "velocity":
        y = interp.velocity(x, eps, t)
    elif target == "noise":
        y = eps
    else:
        y = -eps / _expand(interp.sigma(t), x)
    return TrainingExample(t=t, eps=eps, x_t=x_t, target=y)


def training_loss(
    prediction: Tensor,
    x: Tensor,
    eps: Tensor,
    t: Tensor,
    interpolant: str | Interpolant,
    target: str,
) -> Tensor:
    """Per-sample loss (B,), the mean of squares over the non-batch dimensions.

    - velocity: |v_hat - (d_alpha x + d_sigma eps)|^2                          (paper eq. vel loss)
    - noise:    |e_hat - eps|^2
    - score:    |sigma s_hat + eps|^2 = sigma^2 |s_hat + eps / sigma|^2.  The paper's unweighted score loss
      |s_hat + eps / sigma|^2 has a target of size 1/sigma and explodes as t -> 0; weighting by sigma^2
      (DDPM / Song et al.'s lambda = sigma^2) keeps every t on the same scale and has the same minimiser.
    """
    interp = get_interpolant(interpolant)
    target = check_target(target)
    t = _check_batch_time(t, x)
    if prediction.shape != x.shape:
        raise SIPError(f"prediction shape {tuple(prediction.shape)} differs from data shape {tuple(x.shape)}")
    if target == "velocity":
        residual = prediction - interp.velocity(x, eps, t)
    elif target == "noise":
        residual = prediction - eps
    else:
        residual = _expand(interp.sigma(t), x) * prediction + eps
    return residual.pow(2).flatten(1).mean(dim=1)
