"""Conversions v <-> s <-> eps <-> data against closed-form fields, round trips, training targets and losses."""

from __future__ import annotations

import itertools

import pytest
import torch

from policy.sip import (
    INTERPOLANTS,
    TARGETS,
    TRAIN_EPS,
    SIPError,
    conversion,
    convert,
    get_interpolant,
    sample_train_times,
    train_time_range,
    training_example,
    training_loss,
)
from tests.support.exact import GAUSSIAN, MIXTURE_1D, Mixture

T64 = torch.float64


def _points(
    mix: Mixture, n: int = 64, lo: float = 0.02, hi: float = 0.98
) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(7)
    x = 2.0 * torch.randn(n, mix.dim, generator=g, dtype=T64)
    t = lo + (hi - lo) * torch.rand(n, generator=g, dtype=T64)
    return x, t


@pytest.mark.parametrize("mix", [GAUSSIAN, MIXTURE_1D], ids=["gaussian", "mixture"])
@pytest.mark.parametrize("name", INTERPOLANTS)
def test_conversions_reproduce_the_exact_fields(mix: Mixture, name: str) -> None:
    """Each target's exact field, converted, equals the other exact fields (written independently)."""
    x, t = _points(mix)
    exact = {q: mix.field(name, q, x, t) for q in ("velocity", "score", "noise", "data")}
    for target, quantity in itertools.product(TARGETS, exact):
        got = convert(exact[target], x, t, name, target, quantity)
        torch.testing.assert_close(got, exact[quantity], rtol=1e-10, atol=1e-10, msg=f"{target}->{quantity}")


def test_stein_relation_and_the_paper_formula_with_its_typo_fixed() -> None:
    """s = -E[eps|x] / sigma; v = (d_alpha / alpha) x + sigma (d_alpha sigma - alpha d_sigma) / alpha * s."""
    x, t = _points(MIXTURE_1D)
    for name in INTERPOLANTS:
        interp = get_interpolant(name)
        a, s, da, ds = (c[:, None] for c in interp.coefficients(t))
        score, noise = MIXTURE_1D.field(name, "score", x, t), MIXTURE_1D.field(name, "noise", x, t)
        torch.testing.assert_close(score, -noise / s, rtol=1e-12, atol=1e-12)
        v = da / a * x + s * (da * s - a * ds) / a * score
        torch.testing.assert_close(v, MIXTURE_1D.field(name, "velocity", x, t), rtol=1e-10, atol=1e-10)
        # The paper's formula as printed, (alpha / alpha) x, is wrong wherever d_alpha != 1.
        printed = x + s * (da * s - a * ds) / a * score
        assert (printed - v).abs().max() > 0.1


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
@pytest.mark.parametrize("name", INTERPOLANTS)
def test_round_trips_to_float_precision(dtype: torch.dtype, tol: float, name: str) -> None:
    g = torch.Generator().manual_seed(3)
    x = torch.randn(256, 16, 2, generator=g, dtype=dtype)
    y = torch.randn(256, 16, 2, generator=g, dtype=dtype)
    t = (0.05 + 0.9 * torch.rand(256, generator=g, dtype=T64)).to(dtype)
    for src, mid in itertools.permutations(TARGETS, 2):
        back = convert(convert(y, x, t, name, src, mid), x, t, name, mid, src)
        err = ((back - y).abs() / (1.0 + y.abs())).max().item()
        assert err < tol, (src, mid, err)
        assert back.dtype == dtype


def _blows_up(pair: tuple[torch.Tensor, torch.Tensor]) -> bool:
    c = torch.stack(pair)
    return bool((~torch.isfinite(c) | (c.abs() > 1e12)).any())  # cos(pi / 2) is 6e-17, not 0


def test_singular_ends_are_where_the_docs_say() -> None:
    one, zero = torch.ones(1, dtype=T64), torch.zeros(1, dtype=T64)
    for name in ("linear", "gvp"):
        for target in ("score", "noise"):  # 1/alpha at t = 1
            assert _blows_up(conversion(name, target, "velocity", one))
        assert not _blows_up(conversion(name, "velocity", "noise", one))
        for target in TARGETS:  # the score needs 1/sigma at t = 0 (except from itself)
            if target != "score":
                assert _blows_up(conversion(name, target, "score", zero))
    for target in TARGETS:  # VP: alpha_1 ~ 0.0066, nothing singular at t = 1
        assert not _blows_up(conversion("vp", target, "velocity", one))


def test_train_time_ranges() -> None:
    assert train_time_range("linear", "velocity") == (0.0, 1.0)
    assert train_time_range("gvp", "velocity") == (0.0, 1.0)
    for name in INTERPOLANTS:
        for target in ("score", "noise"):
            assert train_time_range(name, target) == (TRAIN_EPS, 1.0)
    assert train_time_range("vp", "velocity") == (TRAIN_EPS, 1.0)
    g = torch.Generator().manual_seed(0)
    t = sample_train_times(10000, "vp", "score", generator=g)
    assert t.dtype == torch.float32 and t.shape == (10000,)
    assert t.min() >= TRAIN_EPS and t.max() <= 1.0 and t.min() < 0.01 and t.max() > 0.99


@pytest.mark.parametrize("name", INTERPOLANTS)
@pytest.mark.parametrize("target", TARGETS)
def test_training_example_and_loss_are_minimised_by_the_exact_field(name: str, target: str) -> None:
    """At a fixed t, the loss of the exact field is the irreducible conditional variance, and smaller
    than that of a perturbed field; the score loss stays on the noise loss's scale (sigma^2 weighting)."""
    mix = Mixture([1.0], [[0.7]], [[0.4]])
    g = torch.Generator().manual_seed(11)
    n = 200_000
    x = mix.mu[0] + mix.c[0] * torch.randn(n, 1, generator=g, dtype=T64)
    t = torch.full((n,), 0.3, dtype=T64)
    ex = training_example(x, name, target, generator=g, t=t)
    torch.testing.assert_close(ex.x_t, get_interpolant(name).interpolate(x, ex.eps, t))
    best = mix.field(name, target, ex.x_t, t)
    loss = training_loss(best, x, ex.eps, t, name, target)
    assert loss.shape == (n,)
    interp = get_interpolant(name)
    a, s, da, ds = (float(c) for c in interp.coefficients(torch.tensor([0.3], dtype=T64)))
    s2 = a * a * 0.16 + s * s
    cond_var_eps = 1.0 - s * s / s2  # Var(eps | I_t): Gaussian conditioning
    expected = {
        "noise": cond_var_eps,
        "score": cond_var_eps,  # sigma^2 |s_hat + eps / sigma|^2 = |sigma s_hat + eps|^2 = |eps - E[eps|x]|^2
        "velocity": (ds - da * s / a) ** 2
        * cond_var_eps,  # v - (da x + ds eps) = (ds - da s / a)(E[eps|x] - eps)
    }[target]
    assert loss.mean().item() == pytest.approx(expected, rel=0.02)
    # The exact field is the conditional mean: any change adds its own square (no cross term).
    delta = 0.2 * best + 0.1
    worse = training_loss(best + delta, x, ex.eps, t, name, target)
    added = (delta**2).mean() if target != "score" else (s * s * delta**2).mean()
    assert (worse.mean() - loss.mean()).item() == pytest.approx(added.item(), rel=0.1)
    if target == "score":  # the unweighted target -eps / sigma is what a plain regression would chase
        torch.testing.assert_close(ex.target, -ex.eps / s)


def test_score_loss_is_finite_near_the_data_end() -> None:
    x = torch.randn(512, 8)
    t = torch.full((512,), TRAIN_EPS)
    for name in INTERPOLANTS:
        ex = training_example(x, name, "score", t=t)
        loss = training_loss(torch.zeros_like(x), x, ex.eps, t, name, "score")
        assert loss.mean().item() == pytest.approx(1.0, rel=0.1)  # |eps|^2, not |eps / sigma|^2 ~ 1e6


def test_bad_input_is_one_clear_error() -> None:
    x = torch.zeros(4, 2)
    with pytest.raises(SIPError, match="unknown target 'x0'"):
        training_loss(x, x, x, torch.zeros(4), "linear", "x0")
    with pytest.raises(SIPError, match="prediction shape"):
        training_loss(torch.zeros(4, 3), x, x, torch.zeros(4), "linear", "noise")
    with pytest.raises(SIPError, match="unknown quantity"):
        conversion("linear", "noise", "mean", torch.zeros(1))
    with pytest.raises(SIPError, match="float tensor"):
        convert(x, x, torch.zeros(4, dtype=torch.long), "linear", "noise", "velocity")
