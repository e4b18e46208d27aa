"""Each ODE solver's error falls with the step size at its order, with exact fields and exact flow maps.

The reference is the probability-flow ODE's exact map between the grid ends (affine for a Gaussian, the
quantile map for the 1-D mixture), so the error measured is the solver's alone. The step counts lie in the
asymptotic range (checked once: at 8-16 steps RK4's local slope is still 2.4-3.6 on the linear path).
"""

from __future__ import annotations

import pytest
import torch

from policy.sip import INTERPOLANTS, TARGETS, grid_ends, sample
from tests.support.exact import GAUSSIAN, MIXTURE_1D, Mixture

STEPS = {"euler": (64, 128, 256, 512), "heun": (64, 128, 256), "rk4": (32, 64, 128)}
# Bands around the order, far from the neighbouring orders (Euler 1, Heun 2, RK4 4). The slowest to settle
# is VP on the mixture (beta up to 20): local slopes Heun 1.86 / 1.93, RK4 3.60 / 3.87 on these steps.
BANDS = {"euler": (0.85, 1.15), "heun": (1.8, 2.2), "rk4": (3.6, 4.4)}
# The mixture runs each interpolant with a velocity target and a score target (the 1/alpha conversion
# path, shared with noise); the Gaussian runs every target.
CASES = [("gaussian", target) for target in TARGETS] + [("mixture", "velocity"), ("mixture", "score")]


def slope(steps: tuple[int, ...], errors: list[float]) -> float:
    """Least-squares slope of log(error) against log(step size 1/N)."""
    lh = torch.log(1.0 / torch.tensor(steps, dtype=torch.float64))
    le = torch.log(torch.tensor(errors, dtype=torch.float64))
    lh, le = lh - lh.mean(), le - le.mean()
    return float((lh * le).sum() / (lh * lh).sum())


@pytest.mark.parametrize("data,target", CASES)
@pytest.mark.parametrize("name", INTERPOLANTS)
def test_order_of_convergence(data: str, target: str, name: str) -> None:
    mix: Mixture = {"gaussian": GAUSSIAN, "mixture": MIXTURE_1D}[data]
    x = torch.linspace(-2.0, 2.0, 33, dtype=torch.float64)[:, None].repeat(1, mix.dim)
    ends = grid_ends(name, target, "ode")
    exact = mix.flow(name, x, ends.start, ends.stop)
    found = {}
    for solver, steps in STEPS.items():
        errors = []
        for n in steps:
            model = mix.model(name, target)
            result = sample(model, x, f"{n}:{solver}:ode", name, target)
            assert result.nfe == model.calls
            errors.append((result.x - exact).abs().max().item())
        assert min(errors) > 1e-13, "errors at float64 round-off cannot show an order"
        found[solver] = slope(steps, errors)
    for solver, (lo, hi) in BANDS.items():
        assert lo <= found[solver] <= hi, f"{solver}: slope {found[solver]:.2f}, all slopes {found}"


def test_slope_fit() -> None:
    assert slope((10, 20, 40), [1e-2, 2.5e-3, 6.25e-4]) == pytest.approx(2.0)
