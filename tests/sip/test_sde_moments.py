"""SDE samplers with exact fields reproduce the target's mean and variance (20,000 samples, fixed seeds).

The expected law is the exact law of what the sampler returns: the interpolant's marginal at t_stop
pushed through the last step (none: itself; tweedie: E[x* | X]; euler: X - t_stop v(X, t_stop)), by
quadrature. Every interpolant x solver x diffusion runs on a Gaussian; the mixture runs every interpolant
x solver. Targets and last steps rotate over the cases so that each appears with every solver.
"""

from __future__ import annotations

import itertools

import pytest
import torch

from policy.sip import DIFFUSIONS, INTERPOLANTS, TARGETS, Diffusion, grid_ends, sample
from tests.sip.exact import GAUSSIAN_1D, MIXTURE_1D, Mixture

STEPS = {"euler": 200, "heun": 100, "rk4": 100}
LASTS = ("none", "euler", "tweedie")
N_SAMPLES = 20_000
MEAN_TOL = 0.025  # absolute; target std 0.5 (Gaussian) and 1.2 (mixture); sampling sd of the mean <= 0.009
VAR_TOL = 0.05  # relative; sampling sd of the variance ~ 1%, weak error at these steps <= 2.5%


def _cases() -> list[tuple[str, str, str, str, str, str]]:
    cases = []
    for (i, name), (j, solver), (k, diff) in itertools.product(
        enumerate(INTERPOLANTS), enumerate(STEPS), enumerate(DIFFUSIONS)
    ):
        cases.append(("gaussian", name, solver, diff, TARGETS[(i + k) % 3], LASTS[(j + k) % 3]))
    for (i, name), (j, solver) in itertools.product(enumerate(INTERPOLANTS), enumerate(STEPS)):
        diff = DIFFUSIONS[(i + j) % 3]
        cases.append(("mixture", name, solver, diff, TARGETS[(i + 2 * j) % 3], LASTS[(2 * i + j) % 3]))
    return cases


@pytest.mark.parametrize("data,name,solver,diff,target,last", _cases())
def test_sde_reproduces_mean_and_variance(
    data: str, name: str, solver: str, diff: str, target: str, last: str
) -> None:
    mix: Mixture = {"gaussian": GAUSSIAN_1D, "mixture": MIXTURE_1D}[data]
    g = torch.Generator().manual_seed(1234)
    x_init = torch.randn(N_SAMPLES, 1, generator=g)
    model = mix.model(name, target)
    triple = f"{STEPS[solver]}:{solver}:sde:{last}"
    result = sample(model, x_init, triple, name, target, generator=g, diffusion=diff)
    assert result.nfe == model.calls

    t_stop = grid_ends(name, target, "sde", last, diff).stop
    if last == "none":
        push = None
    elif last == "tweedie":
        push = lambda y, t: mix.field(name, "data", y, t)  # noqa: E731
    else:
        push = lambda y, t: y - t_stop * mix.field(name, "velocity", y, t)  # noqa: E731
    mean, var = mix.moments_after(name, t_stop, push)
    got = result.x.double()
    assert abs(got.mean().item() - mean.item()) < MEAN_TOL
    assert abs(got.var().item() / var.item() - 1.0) < VAR_TOL
    # The samples end near the data law itself too (t_stop <= 0.04).
    assert abs(got.var().item() / mix.var.item() - 1.0) < 0.12
    if data == "mixture" and last == "none":  # the mass of the left component survives
        m, s = mix.marginal(name, t_stop)
        below = float((mix.w * torch.special.ndtr((0.0 - m[:, 0]) / s[:, 0])).sum())
        assert abs((got < 0).double().mean().item() - below) < 0.015


@pytest.mark.parametrize("solver", list(STEPS))
def test_zero_diffusion_is_the_ode(solver: str) -> None:
    """w = 0 turns each SDE scheme into its ODE scheme (same grid): the noise is the only difference."""
    x = torch.linspace(-2, 2, 17, dtype=torch.float64)[:, None]
    g = torch.Generator().manual_seed(0)
    ode = sample(MIXTURE_1D.model("gvp", "velocity"), x, f"20:{solver}:ode", "gvp", "velocity")
    sde = sample(
        MIXTURE_1D.model("gvp", "velocity"),
        x,
        f"20:{solver}:sde",
        "gvp",
        "velocity",
        generator=g,
        diffusion=Diffusion("sigma", 0.0),
    )
    torch.testing.assert_close(sde.x, ode.x, rtol=1e-12, atol=1e-12)
    noisy = sample(MIXTURE_1D.model("gvp", "velocity"), x, f"20:{solver}:sde", "gvp", "velocity", generator=g)
    assert (noisy.x - ode.x).abs().max() > 1e-2
