"""The exponential SDE step's coefficients (policy/sip/exponential.py) and the diffusion's decay integral.

Each coefficient is checked against its definition by brute-force quadrature (no integration by parts, no
closed form), and against the known special cases: DDPM's posterior step (VP, sbdm), the ODE's Euler step
(Linear, w = 0) and the singular ends.
"""

from __future__ import annotations

import math

import pytest
import torch

from policy.sip import DIFFUSIONS, GVP, INTERPOLANTS, VP, Diffusion, Interpolant, Linear, get_interpolant
from policy.sip.exponential import step_coefficients

T64 = torch.float64


def integrate(f, lo: float, hi: float, n: int = 20_001) -> float:  # noqa: ANN001
    """Composite Simpson on [lo, hi], uniform in log t (the integrands vary like powers of t)."""
    y = torch.linspace(math.log(lo), math.log(hi), n, dtype=T64)
    u = torch.exp(y)
    w = torch.ones(n, dtype=T64)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    return float((f(u) * u * w).sum() * (y[1] - y[0]) / 3.0)


class LinearByQuadrature(Linear):
    """Linear without its closed forms: Diffusion.decay integrates it numerically."""


class GVPByQuadrature(GVP):
    pass


@pytest.mark.parametrize("kind", ["constant", "sigma"])
@pytest.mark.parametrize("interp", [Linear(), GVP()])
def test_decay_closed_forms_equal_the_quadrature(kind: str, interp: Linear | GVP) -> None:
    copy = LinearByQuadrature() if isinstance(interp, Linear) else GVPByQuadrature()
    d = Diffusion(kind, 0.7)
    lo = torch.tensor([1e-3, 0.01, 0.2, 0.5, 0.9, 0.3], dtype=T64)
    hi = torch.tensor([0.05, 0.3, 0.25, 1.0, 1.0, 0.3], dtype=T64)
    torch.testing.assert_close(d.decay(copy, lo, hi), d.decay(interp, lo, hi), rtol=1e-10, atol=1e-12)
    # from sigma = 0: the integral diverges (the sampler multiplies it by sigma_0 = 0)
    assert d.decay(interp, torch.zeros(1, dtype=T64), torch.full((1,), 0.1, dtype=T64)).isinf().all()
    assert d.decay(copy, torch.zeros(1, dtype=T64), torch.full((1,), 0.1, dtype=T64)).isinf().all()


@pytest.mark.parametrize("kind", DIFFUSIONS)
@pytest.mark.parametrize("name", INTERPOLANTS)
def test_decay_is_the_integral_of_w_over_two_sigma_squared(kind: str, name: str) -> None:
    interp, d = get_interpolant(name), Diffusion(kind, 1.3)
    for lo, hi in [(0.002, 0.04), (0.1, 0.6), (0.55, 0.97)]:
        want = integrate(lambda u: d.w(interp, u) / (2 * interp.sigma(u) ** 2), lo, hi)  # noqa: B023
        got = float(d.decay(interp, torch.tensor([lo], dtype=T64), torch.tensor([hi], dtype=T64)))
        assert got == pytest.approx(want, rel=1e-8)
    if kind == "sbdm" and name != "vp":  # w ~ 1 / alpha: all of the noise estimate is replaced from t = 1
        # (inf for Linear; GVP's alpha_1 = cos(pi / 2) is 6e-17 in floating point: exp(-decay) < 1e-20)
        assert float(d.decay(interp, torch.tensor([0.5], dtype=T64), torch.ones(1, dtype=T64))) > 46
    zero = Diffusion(kind, 0.0).decay(interp, torch.tensor([0.0, 0.5], dtype=T64), torch.ones(2, dtype=T64))
    assert torch.equal(zero, torch.zeros(2, dtype=T64))


def brute_force(interp: Interpolant, d: Diffusion, ts: float, te: float) -> tuple[float, float, float, float]:
    """(psi, a0, a1, noise variance) from their definitions on one fine grid, uniform in log t:
    Psi(te, u) = exp(-int_te^u L) by a cumulative trapezoid, L = d_sigma / sigma + w / (2 sigma^2),
    c = D / sigma + w alpha / (2 sigma^2); a0 = int Psi c, a1 = int Psi c (ts - u) / (ts - te), var = int Psi^2 w."""
    n = 40_001
    y = torch.linspace(math.log(te), math.log(ts), n, dtype=T64)
    u = torch.exp(y)
    dy = float(y[1] - y[0])
    sigma, w = interp.sigma(u), d.w(interp, u)
    rate = (interp.d_sigma(u) / sigma + w / (2 * sigma**2)) * u
    psi = torch.exp(-torch.cat([torch.zeros(1, dtype=T64), torch.cumsum(0.5 * (rate[1:] + rate[:-1]) * dy, 0)]))
    c = interp.det(u) / sigma + w * interp.alpha(u) / (2 * sigma**2)
    simpson = torch.ones(n, dtype=T64)
    simpson[1:-1:2], simpson[2:-1:2] = 4.0, 2.0

    def q(f: torch.Tensor) -> float:
        return float((f * u * simpson).sum() * dy / 3.0)

    return float(psi[-1]), q(psi * c), q(psi * c * (ts - u) / (ts - te)), q(psi**2 * w)


@pytest.mark.parametrize("kind", DIFFUSIONS)
@pytest.mark.parametrize("name", INTERPOLANTS)
def test_step_coefficients_are_the_variation_of_constants_integrals(kind: str, name: str) -> None:
    interp, d = get_interpolant(name), Diffusion(kind, 0.8)
    ts_list, te_list = [0.7, 0.3, 0.95], [0.45, 0.05, 0.9]
    got = step_coefficients(interp, d, torch.tensor(ts_list, dtype=T64), torch.tensor(te_list, dtype=T64))
    for i, (ts, te) in enumerate(zip(ts_list, te_list, strict=True)):
        psi, a0, a1, var = brute_force(interp, d, ts, te)
        assert float(got.psi[i]) == pytest.approx(psi, rel=1e-7)
        assert float(got.a0[i]) == pytest.approx(a0, rel=1e-7)
        assert float(got.a1[i]) == pytest.approx(a1, rel=1e-7)
        assert float(got.noise_std[i]) ** 2 == pytest.approx(var, rel=1e-7)


def test_vp_sbdm_step_is_ddpm_posterior() -> None:
    """x_te = psi x_ts + a0 x0 + noise_std z is DDPM's q(x_te | x_ts, x0): with abar = alpha^2,
    mean sqrt(abar_ts / abar_te) (1 - abar_te) / (1 - abar_ts) x_ts + sqrt(abar_te) (1 - abar_ts / abar_te) /
    (1 - abar_ts) x0, variance (1 - abar_te) / (1 - abar_ts) (1 - abar_ts / abar_te)."""
    vp = VP()
    ts = torch.linspace(0.1, 1.0, 10, dtype=T64)
    te = ts - 0.09
    got = step_coefficients(vp, Diffusion("sbdm"), ts, te)
    a_s, a_e = vp.alpha(ts) ** 2, vp.alpha(te) ** 2
    beta = 1 - a_s / a_e
    torch.testing.assert_close(got.psi, torch.sqrt(a_s / a_e) * (1 - a_e) / (1 - a_s), rtol=1e-12, atol=0)
    torch.testing.assert_close(got.a0, torch.sqrt(a_e) * beta / (1 - a_s), rtol=1e-12, atol=0)
    torch.testing.assert_close(got.noise_std**2, (1 - a_e) / (1 - a_s) * beta, rtol=1e-10, atol=0)


def test_linear_without_diffusion_is_the_euler_step() -> None:
    """Linear, w = 0: x + (te - ts) (x - x0) / ts = (te / ts) x + (1 - te / ts) x0."""
    ts = torch.tensor([1.0, 0.6, 0.2], dtype=T64)
    te = torch.tensor([0.8, 0.3, 0.0], dtype=T64)
    got = step_coefficients(Linear(), Diffusion("sbdm", 0.0), ts, te)
    torch.testing.assert_close(got.psi, te / ts, rtol=1e-15, atol=0)
    torch.testing.assert_close(got.a0, 1 - te / ts, rtol=1e-15, atol=0)
    assert torch.equal(got.noise_std, torch.zeros(3, dtype=T64))


@pytest.mark.parametrize("name", ["linear", "gvp"])
def test_singular_ends(name: str) -> None:
    """From t = 1 with sbdm (w infinite): nothing of x is kept, x_te ~ N(alpha_te x0, sigma_te^2). Into t = 0:
    x_0 = x0 exactly (psi 0, weights 1, no noise), for every diffusion."""
    interp = get_interpolant(name)
    first = step_coefficients(interp, Diffusion("sbdm"), torch.ones(1, dtype=T64), torch.full((1,), 0.8, dtype=T64))
    t = torch.full((1,), 0.8, dtype=T64)
    assert float(first.psi) < 1e-15  # GVP: alpha_1 = cos(pi / 2) = 6e-17 in floating point
    torch.testing.assert_close(first.a0, interp.alpha(t), rtol=1e-14, atol=0)
    torch.testing.assert_close(first.noise_std, interp.sigma(t), rtol=1e-14, atol=0)
    for kind in DIFFUSIONS:
        last = step_coefficients(interp, Diffusion(kind), torch.full((1,), 0.2, dtype=T64), torch.zeros(1, dtype=T64))
        assert (float(last.psi), float(last.a0), float(last.a1), float(last.noise_std)) == (0.0, 1.0, 1.0, 0.0)
    for kind in DIFFUSIONS:  # one step across the whole interval
        one = step_coefficients(interp, Diffusion(kind), torch.ones(1, dtype=T64), torch.zeros(1, dtype=T64))
        assert torch.isfinite(torch.stack([one.psi, one.a0, one.a1, one.noise_std])).all()
