"""SDE samplers with exact fields and many steps reproduce the target's mean and variance (20,000 samples).

The expected law is the exact law of what the sampler returns: the interpolant's marginal at t_stop
pushed through the last step (none: itself; tweedie: E[x* | X]; euler: X - t_stop v(X, t_stop)), by
quadrature. Every interpolant x solver x diffusion runs on a Gaussian; the mixture runs every interpolant
x solver. Targets and last steps rotate over the cases so that each appears with every solver.
Few steps: tests/policy/sip/test_sde_few_steps.py.
"""

from __future__ import annotations

import itertools

import pytest
import torch

from policy.sip import DIFFUSIONS, INTERPOLANTS, TARGETS, grid_ends, sample
from tests.support.exact import GAUSSIAN_1D, MIXTURE_1D, Mixture

STEPS = {"euler": 200, "heun": 100, "rk4": 100}
LASTS = ("none", "euler", "tweedie")
N_SAMPLES = 20_000
MEAN_TOL = 0.025  # absolute; target std 0.5 (Gaussian) and 1.2 (mixture); sampling sd of the mean <= 0.009
# Relative; sampling sd of the variance ~ 1%. Seen: Euler (200 steps) sbdm 4.2%, sigma 1.7%; Heun and RK4
# (100 steps) <= 2.9%. Constant w: its rate w / (2 sigma^2) grows like 1 / t^2 at the data end, where the
# exponential step refreshes all of the noise around the frozen data estimate: Euler converges about as
# sqrt(h) there (seen 10.6% at 200 steps).
VAR_TOL = {"euler": 0.05, "heun": 0.05, "rk4": 0.05, "euler-constant": 0.12}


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
    assert abs(got.var().item() / var.item() - 1.0) < VAR_TOL.get(f"{solver}-{diff}", VAR_TOL[solver])
    # The samples end near the data law itself too (t_stop <= 0.04).
    assert abs(got.var().item() / mix.var.item() - 1.0) < 0.12
    if data == "mixture" and last == "none":  # the mass of the left component survives
        m, s = mix.marginal(name, t_stop)
        below = float((mix.w * torch.special.ndtr((0.0 - m[:, 0]) / s[:, 0])).sum())
        assert abs((got < 0).double().mean().item() - below) < 0.015
