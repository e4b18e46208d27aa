"""Sampler contract: NFE accounting for every triple, grid ends, last steps, shapes, seeds, errors."""

from __future__ import annotations

import itertools

import pytest
import torch

from policy.sip import (
    DIFFUSIONS,
    INTERPOLANTS,
    LAST_STEP_SIZE,
    SAMPLE_EPS,
    TARGETS,
    GridEnds,
    SIPError,
    grid_ends,
    sample,
)
from policy.triple import LAST_STEPS, MODES, SOLVERS, Triple
from tests.support.exact import GAUSSIAN, MIXTURE_1D, CountingModel


@pytest.mark.parametrize("name", INTERPOLANTS)
@pytest.mark.parametrize("target", TARGETS)
def test_nfe_equals_calls_and_triple_nfe_for_every_triple(name: str, target: str) -> None:
    x = torch.randn(3, 2)
    for steps, solver, mode, last in itertools.product((1, 2, 5), SOLVERS, MODES, LAST_STEPS):
        triple = Triple(steps, solver, mode, last)  # type: ignore[arg-type]
        for diff in DIFFUSIONS if mode == "sde" else ("sbdm",):
            model = GAUSSIAN.model(name, target)
            g = torch.Generator().manual_seed(steps)
            result = sample(model, x, triple, name, target, generator=g, diffusion=diff)
            assert result.nfe == model.calls == triple.nfe, (str(triple), diff)
            assert torch.isfinite(result.x).all(), (str(triple), diff)
            ends = grid_ends(name, target, mode, last, diff)
            times = torch.stack(model.times).double()
            assert times.max() <= ends.start + 1e-7 and times.min() >= ends.stop - 1e-7
            assert times[0] == pytest.approx(ends.start)


def test_nfe_at_large_step_counts() -> None:
    for text in ("100:heun:sde:tweedie", "50:euler:sde:euler", "20:rk4:sde:tweedie", "250:euler:ode"):
        model = MIXTURE_1D.model("vp", "velocity")
        result = sample(model, torch.randn(2, 1), text, "vp", "velocity", generator=torch.Generator())
        assert result.nfe == model.calls == Triple.parse(text).nfe


def test_grid_ends_per_configuration() -> None:
    """The ends depend on (interpolant, target, last step) only: SDE grids equal ODE grids for every diffusion."""
    lo, hi = SAMPLE_EPS, 1.0 - SAMPLE_EPS
    for name in ("linear", "gvp"):
        for mode, diff in [("ode", "sbdm"), *(("sde", d) for d in DIFFUSIONS), ("sde", "sbdm:0")]:
            assert grid_ends(name, "velocity", mode, diffusion=diff) == GridEnds(1.0, 0.0, 0.0)
            for target in ("score", "noise"):  # v and x0 divide by alpha, alpha_1 = 0
                assert grid_ends(name, target, mode, diffusion=diff) == GridEnds(hi, lo, lo)
    for target in TARGETS:
        assert grid_ends("vp", target, "ode") == GridEnds(1.0, lo, lo)
        for diff in DIFFUSIONS:
            assert grid_ends("vp", target, "sde", diffusion=diff) == GridEnds(1.0, lo, lo)
    for last in ("euler", "tweedie"):
        assert grid_ends("linear", "velocity", "ode", last) == GridEnds(1.0, LAST_STEP_SIZE, 0.0)
        assert grid_ends("vp", "noise", "sde", last, last_step_size=0.01) == GridEnds(1.0, 0.01, 0.0)
    with pytest.raises(SIPError, match="last_step_size must lie in"):
        grid_ends("vp", "noise", "ode", "tweedie", last_step_size=1e-4)  # below VP's SAMPLE_EPS
    with pytest.raises(SIPError, match="unknown diffusion"):
        grid_ends("vp", "noise", "sde", diffusion="brownian")


@pytest.mark.parametrize("name", INTERPOLANTS)
@pytest.mark.parametrize("target", TARGETS)
def test_last_steps_do_what_they_say(name: str, target: str) -> None:
    """tweedie returns E[x* | X_{t_stop}]; euler takes one ODE Euler step from t_stop to 0 (fine RK4 grid,
    exact flow for reference: what remains is RK4's tiny error)."""
    x = torch.linspace(-2, 2, 9, dtype=torch.float64)[:, None]
    t_stop = grid_ends(name, target, "ode", "tweedie").stop
    start = grid_ends(name, target, "ode", "tweedie").start
    at_stop = MIXTURE_1D.flow(name, x, start, t_stop)
    t = torch.full((9,), t_stop, dtype=torch.float64)
    tweedie = sample(MIXTURE_1D.model(name, target), x, "64:rk4:ode:tweedie", name, target)
    torch.testing.assert_close(tweedie.x, MIXTURE_1D.field(name, "data", at_stop, t), rtol=1e-5, atol=1e-5)
    euler = sample(MIXTURE_1D.model(name, target), x, "64:rk4:ode:euler", name, target)
    expected = at_stop - t_stop * MIXTURE_1D.field(name, "velocity", at_stop, t)
    torch.testing.assert_close(euler.x, expected, rtol=1e-5, atol=1e-5)


def test_one_euler_step_from_pure_noise_gives_the_data_mean() -> None:
    """Linear, velocity: x - v(x, 1) = E[x* | I_1 = x] = E[x*] (I_1 carries no information)."""
    x = torch.randn(64, 2, dtype=torch.float64)
    out = sample(GAUSSIAN.model("linear", "velocity"), x, "1:euler:ode", "linear", "velocity").x
    torch.testing.assert_close(out, GAUSSIAN.mean.expand(64, 2), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("shape", [(5,), (4, 16, 2), (2, 3, 4, 5)])
@pytest.mark.parametrize("mode", MODES)
def test_any_trailing_shape_and_the_cond_passes_through(shape: tuple[int, ...], mode: str) -> None:
    seen = []

    def model(x: torch.Tensor, t: torch.Tensor, cond: object) -> torch.Tensor:
        seen.append(cond)
        assert t.shape == (x.shape[0],) and t.dtype == x.dtype
        return -x * (1.0 + t.reshape(-1, *([1] * (x.ndim - 1))))

    x = torch.randn(*shape)
    cond = {"obs": torch.zeros(shape[0], 3)}
    result = sample(
        model, x, f"3:heun:{mode}:tweedie", "gvp", "noise", generator=torch.Generator(), cond=cond
    )
    assert result.x.shape == shape and result.x.dtype == x.dtype
    assert all(c is cond for c in seen) and len(seen) == result.nfe == 7


def test_seeded_generator_reproduces_and_leaves_the_global_rng_alone() -> None:
    x = torch.randn(8, 16, 2)
    model = MIXTURE_1D.model("linear", "velocity")

    def field(y: torch.Tensor, t: torch.Tensor, cond: object) -> torch.Tensor:
        return model(y.reshape(-1, 1), t.repeat_interleave(32), cond).reshape(y.shape)

    def run(seed: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(seed)
        return sample(field, x, "10:euler:sde:tweedie", "linear", "velocity", generator=g).x

    state = torch.random.get_rng_state()
    a, b, c = run(1), run(1), run(2)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    ode = [sample(field, x, "10:euler:ode", "linear", "velocity").x for _ in range(2)]
    assert torch.equal(ode[0], ode[1])


def test_float32_and_float64_agree() -> None:
    x = torch.linspace(-2, 2, 9, dtype=torch.float64)[:, None]
    r64 = sample(MIXTURE_1D.model("vp", "score"), x, "20:heun:ode:tweedie", "vp", "score").x
    r32 = sample(MIXTURE_1D.model("vp", "score"), x.float(), "20:heun:ode:tweedie", "vp", "score").x
    assert r32.dtype == torch.float32
    torch.testing.assert_close(r32.double(), r64, rtol=1e-4, atol=1e-4)


def test_bad_input_is_one_clear_error() -> None:
    x = torch.zeros(2, 3)
    ok = CountingModel(lambda y, t, c: torch.zeros_like(y))
    with pytest.raises(SIPError, match="bad triple '10:heun'"):
        sample(ok, x, "10:heun", "linear", "velocity")
    with pytest.raises(SIPError, match="unknown solver 'dopri5'"):
        sample(ok, x, "10:dopri5:ode", "linear", "velocity")
    with pytest.raises(SIPError, match="x_init must be a float tensor"):
        sample(ok, torch.zeros(2, 3, dtype=torch.long), "1:euler:ode", "linear", "velocity")
    with pytest.raises(SIPError, match="unknown interpolant"):
        sample(ok, x, "1:euler:ode", "cosine", "velocity")
    with pytest.raises(SIPError, match="unknown target"):
        sample(ok, x, "1:euler:ode", "linear", "x0")
    with pytest.raises(SIPError, match="unknown diffusion"):
        sample(ok, x, "1:euler:sde", "linear", "velocity", diffusion="brownian")
    with pytest.raises(SIPError, match=r"the model returned shape \(2, 4\), expected \(2, 3\)"):
        sample(lambda y, t, c: torch.zeros(2, 4), x, "1:euler:ode", "linear", "velocity")


def test_cached_plans_follow_the_configuration() -> None:
    """Plans are reused per configuration: other VP betas, a custom interpolant or another batch size
    must not pick up a stale plan."""
    from policy.sip import VP, Interpolant

    x = torch.linspace(-2, 2, 9, dtype=torch.float64)[:, None]
    a = sample(MIXTURE_1D.model(VP(), "noise"), x, "8:heun:ode", VP(), "noise").x
    b = sample(MIXTURE_1D.model(VP(), "noise"), x, "8:heun:ode", "vp", "noise").x
    other = VP(beta_min=0.5, beta_max=10.0)
    c = sample(MIXTURE_1D.model(other, "noise"), x, "8:heun:ode", other, "noise").x
    assert torch.equal(a, b) and not torch.allclose(a, c)
    fine = sample(MIXTURE_1D.model(other, "noise"), x, "64:rk4:ode", other, "noise").x
    torch.testing.assert_close(fine, MIXTURE_1D.flow(other, x, 1.0, SAMPLE_EPS), rtol=0, atol=1e-5)

    class Slow(Interpolant):  # alpha = 1 - t^2, sigma = t (not built in: keyed by identity)
        name = "slow"

        def alpha(self, t: torch.Tensor) -> torch.Tensor:
            return 1 - t * t

        def sigma(self, t: torch.Tensor) -> torch.Tensor:
            return t.clone()

        def d_alpha(self, t: torch.Tensor) -> torch.Tensor:
            return -2 * t

        def d_sigma(self, t: torch.Tensor) -> torch.Tensor:
            return torch.ones_like(t)

    slow = Slow()
    got = sample(MIXTURE_1D.model(slow, "velocity"), x, "64:rk4:ode", slow, "velocity").x
    torch.testing.assert_close(got, MIXTURE_1D.flow(slow, x, 1.0, 0.0), rtol=0, atol=1e-6)
    half = sample(MIXTURE_1D.model(slow, "velocity"), x[:4], "64:rk4:ode", slow, "velocity").x
    torch.testing.assert_close(half, got[:4])


def test_bad_last_step_size() -> None:
    x = torch.zeros(2, 3)
    ok = CountingModel(lambda y, t, c: torch.zeros_like(y))
    with pytest.raises(SIPError, match="last_step_size must be a number, got 'big'"):
        sample(ok, x, "1:euler:ode:tweedie", "linear", "velocity", last_step_size="big")  # type: ignore[arg-type]
    with pytest.raises(SIPError, match="last_step_size must lie in"):
        sample(ok, x, "1:euler:ode:tweedie", "linear", "velocity", last_step_size=1.0)


def test_noise_function_draws_every_sde_gaussian() -> None:
    """`noise(x)` replaces the generator: one draw per (sub)step that ends above sigma = 0 (rk4: two per step),
    none for ODE triples; a wrong shape is one clear error."""
    x = torch.randn(6, 2, dtype=torch.float64)
    for triple, draws in [("4:euler:sde", 3), ("4:heun:sde:tweedie", 4), ("3:rk4:sde", 5), ("4:heun:ode", 0)]:
        calls = []

        def noise(y: torch.Tensor) -> torch.Tensor:
            calls.append(y.shape)  # noqa: B023
            return torch.zeros_like(y)

        a = sample(GAUSSIAN.model("linear", "velocity"), x, triple, "linear", "velocity", noise=noise).x
        b = sample(GAUSSIAN.model("linear", "velocity"), x, triple, "linear", "velocity", noise=noise).x
        assert torch.equal(a, b) and len(calls) == 2 * draws and all(s == x.shape for s in calls), triple
    with pytest.raises(SIPError, match=r"noise returned shape \(6, 3\), expected \(6, 2\)"):
        sample(GAUSSIAN.model("linear", "velocity"), x, "2:euler:sde", "linear", "velocity",
               noise=lambda y: torch.zeros(6, 3, dtype=y.dtype))
