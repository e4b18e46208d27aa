"""The diffusion coefficient choices of the reverse-time SDE."""

from __future__ import annotations

import pytest
import torch

from policy.sip import DIFFUSIONS, INTERPOLANTS, VP, Diffusion, SIPError, get_interpolant
from tests.support.exact import MIXTURE_1D

T64 = torch.float64


def test_sbdm_makes_vp_the_ddpm_reverse_sde() -> None:
    t = torch.linspace(0.01, 1.0, 50, dtype=T64)
    torch.testing.assert_close(Diffusion("sbdm").w("vp", t), VP().beta(t), rtol=1e-12, atol=0)
    torch.testing.assert_close(Diffusion("sbdm", 0.5).w("vp", t), 0.5 * VP().beta(t), rtol=1e-12, atol=0)


@pytest.mark.parametrize("name", INTERPOLANTS)
def test_sbdm_forward_drift_does_not_depend_on_the_data(name: str) -> None:
    """With w = 2 sigma (d_sigma - sigma d_alpha / alpha), v + w/2 s = (d_alpha / alpha) x for any data."""
    interp = get_interpolant(name)
    x = torch.linspace(-3, 3, 41, dtype=T64)[:, None]
    t = torch.linspace(0.05, 0.95, 41, dtype=T64)
    w = Diffusion("sbdm").w(interp, t)[:, None]
    v = MIXTURE_1D.field(interp, "velocity", x, t)
    s = MIXTURE_1D.field(interp, "score", x, t)
    torch.testing.assert_close(v + 0.5 * w * s, (interp.d_alpha(t) / interp.alpha(t))[:, None] * x)


@pytest.mark.parametrize("kind", DIFFUSIONS)
@pytest.mark.parametrize("name", INTERPOLANTS)
def test_k_is_w_over_two_sigma(kind: str, name: str) -> None:
    t = torch.linspace(0.02, 0.98, 25, dtype=T64)
    d = Diffusion(kind, 0.7)
    interp = get_interpolant(name)
    torch.testing.assert_close(d.k(interp, t), d.w(interp, t) / (2 * interp.sigma(t)), rtol=1e-12, atol=0)
    assert (d.w(interp, t) > 0).all()
    if kind == "sigma":
        torch.testing.assert_close(d.w(interp, t), 0.7 * interp.sigma(t))
    if kind == "constant":
        torch.testing.assert_close(d.w(interp, t), torch.full_like(t, 0.7))


def test_singular_ends() -> None:
    assert Diffusion("sbdm").singular_at_noise_end("linear")
    assert Diffusion("sbdm").singular_at_noise_end("gvp")
    assert not Diffusion("sbdm").singular_at_noise_end("vp")
    assert not Diffusion("sbdm", 0.0).singular_at_noise_end("linear")
    assert Diffusion("constant").singular_at_data_end()
    assert not Diffusion("sigma").singular_at_data_end()
    # sigma and sbdm keep k finite at the data end; constant does not.
    zero = torch.zeros(1, dtype=T64)
    assert torch.isfinite(Diffusion("sigma").k("linear", zero)).all()
    assert torch.isfinite(Diffusion("sbdm").k("linear", zero)).all()
    assert not torch.isfinite(Diffusion("constant").k("linear", zero)).all()


def test_parse() -> None:
    assert Diffusion.parse(None) == Diffusion("sbdm", 1.0)
    assert Diffusion.parse("sigma:0.5") == Diffusion("sigma", 0.5)
    assert Diffusion.parse(" Constant ") == Diffusion("constant", 1.0)
    assert Diffusion.parse("sbdm", scale=2) == Diffusion("sbdm", 2.0)
    assert Diffusion.parse(Diffusion("sigma", 3.0)) == Diffusion("sigma", 3.0)
    assert str(Diffusion("sigma", 0.5)) == "sigma:0.5"
    with pytest.raises(SIPError, match="unknown diffusion 'linear'"):
        Diffusion.parse("linear")
    with pytest.raises(SIPError, match="scale 'x' is not a number"):
        Diffusion.parse("sbdm:x")
    with pytest.raises(SIPError, match=">= 0"):
        Diffusion("sigma", -1.0)
