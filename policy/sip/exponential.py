"""One step of the reverse-time SDE with its linear part solved exactly (an exponential integrator).

With the data estimate x0 = E[x* | X_t = x], v = (d_sigma / sigma) x - (D / sigma) x0 and
-w/2 s = w / (2 sigma^2) (x - alpha x0), so the reverse SDE of policy/sip/diffusion.py reads

    dX = [L_t X - c_t x0(X, t)] dt + sqrt(w_t) dW-bar,   L_t = d_sigma / sigma + w / (2 sigma^2),   c_t = L_t alpha - d_alpha.

L_t is what breaks explicit steps: with sbdm, w / (2 sigma^2) = D / (alpha sigma) grows like 1 / alpha at the noise
end (about 1000 at t = 0.999 for Linear). Variation of constants solves the linear part from t_s down to t_e < t_s:

    X_te = Psi(te, ts) X_ts + int_te^ts Psi(te, u) c_u x0(X_u, u) du + sigma_te sqrt(1 - rho(te, ts)^2) z,
    rho(te, u) = exp(-int_te^u w / (2 sigma^2)),   Psi(te, u) = sigma_te / sigma_u * rho(te, u),

with z ~ N(0, I) (the Brownian integral's exact variance), Psi and rho in [0, 1] for any step size. As
Psi(te, u) c_u = -d/du [Psi(te, u) alpha_u], the x0 integral has closed weights up to one smooth quadrature:
- x0 held at its value at t_s (exponential Euler): weight a0 = alpha_te - Psi(te, ts) alpha_ts;
- x0 linear in u between its values at t_s and t_e (exponential trapezoid): the t_e value gets
  a1 = alpha_te - 1 / (ts - te) int_te^ts Psi(te, u) alpha_u du and the t_s value a0 - a1.
With x0 held this is DDIM with eta, x_te = alpha_te x0 + sigma_te (rho e + sqrt(1 - rho^2) z) (e the noise estimate),
i.e. DDPM's ancestral step for sbdm with scale 1 and, for Linear with w = 0, the ODE's Euler step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from policy.sip.diffusion import Diffusion
from policy.sip.interpolants import Interpolant

Tensor = torch.Tensor

# int_te^ts Psi alpha du on panels that halve towards t_e, where rho can fall within a tiny interval (constant w
# near sigma = 0); the last 2^-_PANELS of the step takes the value at the lowest node.
_PANELS = 30
_PANEL_NODES, _PANEL_WEIGHTS = (torch.from_numpy(a) for a in np.polynomial.legendre.leggauss(8))


@dataclass(frozen=True)
class StepCoefficients:
    """Per step (float64, shape (n,)): X_te = psi X_ts + a0 x0(ts) [+ a1 (x0(te) - x0(ts))] + noise_std z."""

    psi: Tensor
    a0: Tensor
    a1: Tensor
    noise_std: Tensor


def step_coefficients(interp: Interpolant, diff: Diffusion, t_start: Tensor, t_end: Tensor) -> StepCoefficients:
    """The exact-linear-part coefficients of the steps t_start[i] -> t_end[i] (t_end < t_start, both in [0, 1])."""
    ts, te = t_start.to(torch.float64), t_end.to(torch.float64)
    sigma_e, alpha_e = interp.sigma(te), interp.alpha(te)
    decay = diff.decay(interp, te, ts)
    psi = sigma_e / interp.sigma(ts) * torch.exp(-decay)
    a0 = alpha_e - psi * interp.alpha(ts)
    noise_std = sigma_e * torch.sqrt(-torch.expm1(-2.0 * decay))

    width = ts - te  # (n,)
    edges = torch.pow(0.5, torch.arange(_PANELS, -1, -1, dtype=torch.float64))  # 2^-30 .. 1
    lo, hi = edges[:-1], edges[1:]
    # nodes as fractions of the step above t_e: (panels, 8) -> flat
    frac = (0.5 * (lo + hi))[:, None] + (0.5 * (hi - lo))[:, None] * _PANEL_NODES
    wfrac = (0.5 * (hi - lo))[:, None] * _PANEL_WEIGHTS
    u = te[:, None] + width[:, None] * frac.reshape(1, -1)
    rho_u = torch.exp(-diff.decay(interp, te[:, None].expand_as(u), u))
    g = sigma_e[:, None] / interp.sigma(u) * rho_u * interp.alpha(u)
    # the tail below the first panel at the value of its lowest node (0 where sigma_te = 0: Psi(0, u > 0) = 0)
    integral_frac = (g * wfrac.reshape(1, -1)).sum(1) + g[:, 0] * edges[0]  # int / width
    a1 = alpha_e - integral_frac
    return StepCoefficients(psi=psi, a0=a0, a1=a1, noise_std=noise_std)
