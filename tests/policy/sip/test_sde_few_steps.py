"""Few-step SDE sampling with exact fields: the terminal law's mean and std at 5, 10 and 25 steps.

Every interpolant x target x solver x last step runs with the default diffusion (sbdm) on the issue's Gaussian
N(-0.7, 2^2); every interpolant x target x solver (last steps rotating) on a 1-D and a 2-D Gaussian mixture and
a 2-D Gaussian; other diffusions run every interpolant x solver on the Gaussian (float64, N_SAMPLES samples,
fixed seeds). The expected law is the exact law of what the sampler returns: the interpolant's marginal at
t_stop pushed through the last step (quadrature in 1-D, REF_SAMPLES exact draws in 2-D). Per coordinate:

    |mean - m| / s  <=  Z * se_mean + C_mean / N^p        |std / s - 1|  <=  Z * se_std + C_std / N^p

with se_mean = 1 / sqrt(n), se_std = sqrt((kurtosis - 1) / (4 n)) (the sample's own kurtosis) and Z = 4, plus
the 2-D reference's own sampling error. (C_mean, C_std, p) = TOL[solver] is the stated discretisation
tolerance: the schemes keep the data estimate's posterior mean where the exact SDE would draw from the
posterior, so the samples come out too narrow by an amount that falls with N. The worst cases measured are in
docs/sip.md (VP on the 2-D Gaussian's std-0.5 coordinate). With point-mass data every data estimate is exact,
and there the schemes are exact at any step count.
"""

from __future__ import annotations

import functools
import itertools
import math

import pytest
import torch

from policy.sip import INTERPOLANTS, TARGETS, Diffusion, grid_ends, sample
from tests.support.exact import GAUSSIAN, MIXTURE_1D, MIXTURE_2D, POINT_2D, WIDE_1D, Mixture

Tensor = torch.Tensor
T64 = torch.float64
N_SAMPLES = 4_000
REF_SAMPLES = 50_000
Z = 4.0
STEPS = (5, 10, 25)
SOLVERS = ("euler", "heun", "rk4")
LASTS = ("none", "euler", "tweedie")
# Discretisation tolerance (C_mean, C_std, p): C / N^p on |mean error| / s and on |std / s - 1|, per solver.
TOL = {"euler": (0.1, 1.15, 0.5), "heun": (0.1, 2.0, 1.0), "rk4": (0.1, 0.9, 1.0)}
DATA = {"wide": WIDE_1D, "gaussian_2d": GAUSSIAN, "mixture_1d": MIXTURE_1D, "mixture_2d": MIXTURE_2D}


@functools.cache
def expected_law(data: str, name: str, target: str, last: str) -> tuple[Tensor, Tensor, float]:
    """(mean (D,), std (D,), relative sampling error of the reference) of what the sampler should return."""
    mix = DATA[data]
    t_stop = grid_ends(name, target, "sde", last).stop
    if last == "none":
        push = None
    elif last == "tweedie":
        push = lambda y, t: mix.field(name, "data", y, t)  # noqa: E731
    else:
        push = lambda y, t: y - t_stop * mix.field(name, "velocity", y, t)  # noqa: E731
    if mix.dim == 1:
        mean, var = mix.moments_after(name, t_stop, push)
        return mean.reshape(1), var.sqrt().reshape(1), 0.0
    y = mix.sample_marginal(name, t_stop, REF_SAMPLES, torch.Generator().manual_seed(99))
    if push is not None:
        y = push(y, torch.full((REF_SAMPLES,), t_stop, dtype=T64))
    return y.mean(0), y.std(0), Z / math.sqrt(REF_SAMPLES)


def run(mix: Mixture, name: str, target: str, triple: str, diffusion: str, seed: int = 0) -> Tensor:
    g = torch.Generator().manual_seed(seed)
    x_init = torch.randn(N_SAMPLES, mix.dim, generator=g, dtype=T64)
    model = mix.model(name, target)
    result = sample(model, x_init, triple, name, target, generator=g, diffusion=diffusion)
    assert result.nfe == model.calls
    return result.x


def errors(data: str, name: str, target: str, solver: str, last: str, steps: int, diffusion: str
           ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(|mean error| / s, |std / s - 1|, mean allowance from sampling, std allowance from sampling) per dim."""
    x = run(DATA[data], name, target, f"{steps}:{solver}:sde:{last}", diffusion)
    assert torch.isfinite(x).all()
    mean, std, ref = expected_law(data, name, target, last)
    n = x.shape[0]
    centred = x - x.mean(0)
    kurt = (centred**4).mean(0) / (centred**2).mean(0) ** 2
    se_std = torch.sqrt((kurt - 1.0) / (4 * n))
    return ((x.mean(0) - mean).abs() / std, (x.std(0) / std - 1.0).abs(),
            torch.full_like(std, Z / math.sqrt(n) + ref), Z * se_std + ref)


def _check(data: str, name: str, target: str, solver: str, last: str, diffusion: str) -> None:
    c_mean, c_std, power = TOL[solver]
    for steps in STEPS:
        d_mean, d_std, mc_mean, mc_std = errors(data, name, target, solver, last, steps, diffusion)
        where = f"{steps}:{solver}:sde:{last} {data} {name}/{target}/{diffusion}"
        tol = steps**-power
        assert (d_mean <= mc_mean + c_mean * tol).all(), f"{where}: mean off by {d_mean.tolist()} data stds"
        assert (d_std <= mc_std + c_std * tol).all(), f"{where}: std off by {d_std.tolist()} (relative)"


@pytest.mark.parametrize("name", INTERPOLANTS)
@pytest.mark.parametrize("target", TARGETS)
def test_few_step_sde_matches_the_exact_law(name: str, target: str) -> None:
    """The issue's Gaussian: every solver x last step."""
    for solver, last in itertools.product(SOLVERS, LASTS):
        _check("wide", name, target, solver, last, "sbdm")


@pytest.mark.parametrize("data", ["mixture_1d", "gaussian_2d", "mixture_2d"])
@pytest.mark.parametrize("name", INTERPOLANTS)
@pytest.mark.parametrize("target", TARGETS)
def test_few_step_sde_matches_the_exact_law_of_mixtures(data: str, name: str, target: str) -> None:
    """Every solver; the last steps rotate over the targets, so each (solver, last) pair runs per interpolant."""
    for k, solver in enumerate(SOLVERS):
        _check(data, name, target, solver, LASTS[(k + TARGETS.index(target)) % 3], "sbdm")


@pytest.mark.parametrize("diffusion", ["sigma", "constant", "sbdm:0.3", "sbdm:3"])
@pytest.mark.parametrize("name", INTERPOLANTS)
def test_few_step_sde_other_diffusions(diffusion: str, name: str) -> None:
    for k, solver in enumerate(SOLVERS):
        _check("wide", name, TARGETS[k], solver, LASTS[k], diffusion)


@pytest.mark.parametrize("name", INTERPOLANTS)
@pytest.mark.parametrize("diffusion", ["sbdm", "sigma", "constant"])
def test_exact_data_estimate_makes_every_step_count_exact(name: str, diffusion: str) -> None:
    """Point-mass data: x0 = E[x* | x] is exact and constant, so the only approximation of the schemes is gone;
    the samples at t_stop follow N(alpha m, sigma^2) exactly for 1, 2 or 5 steps (1:euler is one step from pure
    noise)."""
    for steps, solver in itertools.product((1, 2, 5), SOLVERS):
        x = run(POINT_2D, name, "velocity", f"{steps}:{solver}:sde", diffusion, seed=steps)
        t_stop = grid_ends(name, "velocity", "sde", diffusion=diffusion).stop
        m, s = POINT_2D.marginal(name, t_stop)
        if float(s.max()) == 0.0:  # Linear / GVP reach t = 0: the point itself
            torch.testing.assert_close(x, m.expand_as(x), rtol=0, atol=1e-12)
            continue
        n = x.shape[0]
        assert ((x.mean(0) - m[0]).abs() / s[0] < Z / math.sqrt(n)).all(), (steps, solver)
        assert ((x.std(0) / s[0] - 1).abs() < Z / math.sqrt(2 * n)).all(), (steps, solver)


# The issue's cases on N(-0.7, 2^2) (std 33.8, 6.48, 2.39 and 2.007 before) and the relative std error allowed.
ISSUE_CASES = {"10:heun:sde:tweedie": 0.06, "10:euler:sde:none": 0.22, "20:rk4:sde:tweedie": 0.02,
               "50:euler:sde:euler": 0.06}


@pytest.mark.parametrize("triple", list(ISSUE_CASES))
@pytest.mark.parametrize("name", ["linear", "gvp"])
def test_the_issue_table(triple: str, name: str) -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(20_000, 1, generator=g, dtype=T64)
    out = sample(WIDE_1D.model(name, "velocity"), x, triple, name, "velocity", generator=g).x
    assert abs(out.mean().item() + 0.7) < 0.06
    assert abs(out.std().item() / 2.0 - 1.0) < ISSUE_CASES[triple]


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("diffusion", ["sbdm:0", "constant:0", "sigma:0"])
def test_zero_diffusion_is_the_ode(solver: str, diffusion: str) -> None:
    """w = 0 runs the ODE scheme itself (no error from 0 * inf in k, no noise drawn)."""
    x = torch.linspace(-2, 2, 17, dtype=T64)[:, None]
    for name, target in [("linear", "velocity"), ("gvp", "noise"), ("vp", "score")]:
        for steps, last in [(5, "none"), (10, "tweedie")]:
            ode = sample(MIXTURE_1D.model(name, target), x, f"{steps}:{solver}:ode:{last}", name, target)
            g = torch.Generator().manual_seed(0)
            state = g.get_state()
            sde = sample(MIXTURE_1D.model(name, target), x, f"{steps}:{solver}:sde:{last}", name, target,
                         generator=g, diffusion=diffusion)
            assert torch.equal(sde.x, ode.x) and sde.nfe == ode.nfe
            assert torch.equal(g.get_state(), state)
    assert Diffusion.parse(diffusion).k("linear", torch.tensor([1.0, 0.0], dtype=T64)).eq(0).all()
