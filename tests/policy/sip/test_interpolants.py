"""Interpolant endpoints, derivatives and dtype handling (data at t = 0, noise at t = 1)."""

from __future__ import annotations

import math

import pytest
import torch

from policy.sip import GVP, INTERPOLANTS, VP, Linear, SIPError, get_interpolant

T64 = torch.float64


def _t(values: list[float], dtype: torch.dtype = T64) -> torch.Tensor:
    return torch.tensor(values, dtype=dtype)


@pytest.mark.parametrize("name", INTERPOLANTS)
def test_data_end_is_exact(name: str) -> None:
    interp = get_interpolant(name)
    zero = _t([0.0])
    assert interp.alpha(zero).item() == 1.0
    assert interp.sigma(zero).item() == 0.0
    x = torch.randn(5, 3, 2, dtype=T64)
    eps = torch.randn(5, 3, 2, dtype=T64)
    assert torch.equal(interp.interpolate(x, eps, torch.zeros(5, dtype=T64)), x)


@pytest.mark.parametrize("name", ["linear", "gvp"])
def test_noise_end_is_pure_noise(name: str) -> None:
    interp = get_interpolant(name)
    one = _t([1.0])
    assert abs(interp.alpha(one).item()) < 1e-15
    assert interp.sigma(one).item() == pytest.approx(1.0, abs=1e-15)
    assert interp.alpha_at_noise_end == 0.0
    x, eps = torch.randn(4, 7, dtype=T64), torch.randn(4, 7, dtype=T64)
    torch.testing.assert_close(interp.interpolate(x, eps, torch.ones(4, dtype=T64)), eps, rtol=0, atol=1e-15)


def test_vp_noise_end_stops_at_its_stated_alpha() -> None:
    vp = VP()
    expected = math.exp(-5.025)  # exp(-(beta_min + (beta_max - beta_min) / 2) / 2)
    assert vp.alpha_at_noise_end == pytest.approx(expected, rel=1e-12)
    assert vp.alpha(_t([1.0])).item() == pytest.approx(expected, rel=1e-12)
    assert 0.0065 < expected < 0.0066
    assert vp.sigma(_t([1.0])).item() == pytest.approx(math.sqrt(1 - expected**2), rel=1e-12)


def test_vp_alpha_is_the_integral_of_beta() -> None:
    """alpha_t = exp(-1/2 int_0^t beta): DDPM's orientation, beta small (0.1) near the data."""
    vp = VP()
    s = torch.linspace(0.0, 1.0, 200001, dtype=T64)
    beta = 0.1 + 19.9 * s
    cumulative = torch.cat(
        [torch.zeros(1, dtype=T64), torch.cumsum(0.5 * (beta[1:] + beta[:-1]) * (s[1] - s[0]), 0)]
    )
    torch.testing.assert_close(vp.alpha(s), torch.exp(-0.5 * cumulative), rtol=1e-9, atol=0)
    assert vp.beta(_t([0.0])).item() == pytest.approx(0.1)
    assert vp.beta(_t([1.0])).item() == pytest.approx(20.0)


def test_closed_forms_match_the_convention() -> None:
    t = torch.linspace(0, 1, 11, dtype=T64)
    torch.testing.assert_close(Linear().alpha(t), 1 - t)
    torch.testing.assert_close(Linear().sigma(t), t)
    torch.testing.assert_close(GVP().alpha(t), torch.cos(math.pi * t / 2))
    torch.testing.assert_close(GVP().sigma(t), torch.sin(math.pi * t / 2))


@pytest.mark.parametrize("name", INTERPOLANTS)
def test_monotone_and_variance(name: str) -> None:
    interp = get_interpolant(name)
    t = torch.linspace(0, 1, 1001, dtype=T64)
    a, s = interp.alpha(t), interp.sigma(t)
    assert (a[1:] < a[:-1]).all() and (s[1:] > s[:-1]).all()
    if name in ("vp", "gvp"):
        torch.testing.assert_close(a**2 + s**2, torch.ones_like(t), rtol=0, atol=1e-14)


@pytest.mark.parametrize("name", INTERPOLANTS)
def test_derivatives_match_finite_differences(name: str) -> None:
    interp = get_interpolant(name)
    t = torch.linspace(0.01, 0.99, 99, dtype=T64)
    h = 1e-6
    for f, df in ((interp.alpha, interp.d_alpha), (interp.sigma, interp.d_sigma)):
        fd = (f(t + h) - f(t - h)) / (2 * h)
        torch.testing.assert_close(df(t), fd, rtol=1e-7, atol=1e-8)
    generic = interp.alpha(t) * interp.d_sigma(t) - interp.sigma(t) * interp.d_alpha(t)
    torch.testing.assert_close(interp.det(t), generic, rtol=1e-12, atol=0)
    assert (interp.det(t) > 0).all()


@pytest.mark.parametrize("name", INTERPOLANTS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_vectorised_over_any_shape_and_dtype(name: str, dtype: torch.dtype) -> None:
    interp = get_interpolant(name)
    t = torch.rand(3, 4, dtype=dtype) * 0.98 + 0.01
    for out in (*interp.coefficients(t), interp.det(t)):
        assert out.shape == t.shape and out.dtype == dtype
    if dtype == torch.float32:
        ref = interp.coefficients(t.double())
        for got, want in zip(interp.coefficients(t), ref, strict=True):
            torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-6)


def test_velocity_is_the_time_derivative_of_the_interpolant() -> None:
    x, eps = torch.randn(6, 5, dtype=T64), torch.randn(6, 5, dtype=T64)
    t = torch.linspace(0.1, 0.9, 6, dtype=T64)
    for name in INTERPOLANTS:
        interp = get_interpolant(name)
        fd = (interp.interpolate(x, eps, t + 1e-6) - interp.interpolate(x, eps, t - 1e-6)) / 2e-6
        torch.testing.assert_close(interp.velocity(x, eps, t), fd, rtol=1e-6, atol=1e-7)


def test_bad_input_is_one_clear_error() -> None:
    with pytest.raises(SIPError, match="unknown interpolant 'cosine'.*linear, vp, gvp"):
        get_interpolant("cosine")
    x = torch.zeros(2, 3)
    with pytest.raises(SIPError, match="float tensor"):
        Linear().interpolate(x, x, torch.tensor([0, 1]))
    with pytest.raises(SIPError, match=r"shape \(B,\)"):
        Linear().interpolate(x, x, torch.zeros(3))
    with pytest.raises(SIPError, match="beta_min"):
        VP(beta_min=0.0)
    assert isinstance(get_interpolant(" GVP "), GVP)
