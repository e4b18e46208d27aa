"""ODE and SDE samplers for a network that predicts velocity, score or noise (data at t = 0, noise at t = 1).

    result = sample(model, x_init, "10:heun:sde:tweedie", "linear", "velocity", generator=g, cond=obs)
    result.x    # samples, shape of x_init
    result.nfe  # network calls actually made (== Triple.nfe)

`model(x, t, cond)` returns the network's prediction of `target`; t is a float tensor of shape (B,) in x's
dtype (never cast to an integer). Integration runs on a uniform grid from t_start (near 1) down to t_stop:
- ODE: dx/dt = v(x, t) with Euler, Heun (2 calls a step) or classic RK4 (4 calls a step).
- SDE: the paper's reverse-time SDE dX = [v - w/2 s] dt + sqrt(w) dW-bar, t: 1 -> 0, with its linear part
  solved exactly and the data estimate x0 = E[x* | X_t] as the only approximated term (policy/sip/exponential.py):
  euler = exponential Euler (x0 held over the step: DDIM with eta, DDPM's ancestral step for sbdm), heun =
  exponential trapezoid (predictor: that step with the step's Gaussian z; corrector: x0 linear in t between its
  values at both ends, the same z), rk4 = two heun half steps (4 calls, the RK4 stage times t, mid, mid, t').
  The Gaussian of each step has the exact variance of its Brownian integral. Every factor lies in [0, 1] for any
  step, so few steps are stable wherever w is large (sbdm near t = 1). A diffusion of scale 0 runs the ODE scheme.
- Last step (one more call): none (stop at t_stop), euler (one ODE Euler step from t_stop to 0), tweedie
  (the data estimate E[x* | X_{t_stop}] = (x - sigma e) / alpha).
Every evaluation is ONE network call: v, e and x0 are affine in the network output with coefficients that depend
on t only (policy/sip/targets.py); they are computed once for the whole grid and cached per configuration (with
batch size, dtype, device), so a step costs the network call plus a few tensor operations. The cached (B,) time
tensors go to the model as they are: a model must not modify t in place.

Grid ends (see `grid_ends`), with SAMPLE_EPS = 1e-3, the same for ODE and SDE and every diffusion (the exact linear
part never evaluates w or k at a singular end):
- t_start = 1 - SAMPLE_EPS for Linear / GVP with a score or noise target (v and x0 divide by alpha, alpha_1 = 0);
  otherwise t_start = 1 (VP: alpha_1 ~ 0.0066, nothing is singular).
- t_stop = 0 only for Linear / GVP with a velocity target; otherwise SAMPLE_EPS (VP: D and d_sigma are infinite
  at t = 0; score / noise targets are not trained below 1e-3).
- With a last step, t_stop = last_step_size (default 0.04, SiT's default) and the last step reaches t = 0.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from policy.sip.diffusion import Diffusion
from policy.sip.errors import SIPError
from policy.sip.exponential import step_coefficients
from policy.sip.interpolants import GVP, VP, Interpolant, Linear, get_interpolant
from policy.sip.targets import check_target, conversion
from policy.triple import Triple, TripleError

Tensor = torch.Tensor
Model = Callable[[Tensor, Tensor, Any], Tensor]
Noise = Callable[[Tensor], Tensor]  # x -> a standard normal tensor shaped like x

SAMPLE_EPS = 1e-3
LAST_STEP_SIZE = 0.04


@dataclass
class SampleResult:
    x: Tensor
    nfe: int


@dataclass(frozen=True)
class GridEnds:
    start: float  # t of x_init
    stop: float  # t where the integration steps end
    final: float  # t of the returned samples (0 after a last step, else stop)


def grid_ends(
    interpolant: str | Interpolant,
    target: str,
    mode: str,
    last: str = "none",
    diffusion: str | Diffusion | None = None,
    last_step_size: float = LAST_STEP_SIZE,
) -> GridEnds:
    """Where the time grid starts and stops for (interpolant, target, last step).

    `mode` and `diffusion` are checked but move no end: the SDE step solves the diffusion's part exactly and
    needs only the data estimate, which is finite wherever the ODE's velocity is.
    """
    interp = get_interpolant(interpolant)
    target = check_target(target)
    if mode not in ("ode", "sde"):
        raise SIPError(f"unknown mode {mode!r} (choose from ode, sde)")
    if last not in ("none", "euler", "tweedie"):
        raise SIPError(f"unknown last step {last!r} (choose from none, euler, tweedie)")
    Diffusion.parse(diffusion)

    start = 1.0
    if interp.alpha_at_noise_end == 0.0 and target != "velocity":
        start = 1.0 - SAMPLE_EPS
    stop = 0.0
    if interp.name == "vp" or interp.alpha_at_noise_end != 0.0 or target != "velocity":
        stop = SAMPLE_EPS

    if last != "none":
        size = _number(last_step_size, "last_step_size")
        if not (stop <= size < start):
            raise SIPError(
                f"last_step_size must lie in [{stop:g}, {start:g}) for this configuration, got {last_step_size!r}"
            )
        stop = size
    return GridEnds(start=start, stop=stop, final=0.0 if last != "none" else stop)


def time_grid(ends: GridEnds, steps: int) -> Tensor:
    """steps + 1 float64 times from ends.start down to ends.stop (uniform)."""
    if steps < 1:
        raise SIPError(f"steps must be >= 1, got {steps}")
    return torch.linspace(ends.start, ends.stop, steps + 1, dtype=torch.float64)


def stage_times(grid: Tensor, solver: str) -> Tensor:
    """(steps, stages) times at which `solver` evaluates the field on `grid` (RK4: its two middle stages share
    the midpoint)."""
    if solver == "euler":
        return grid[:-1, None]
    if solver == "heun":
        return torch.stack([grid[:-1], grid[1:]], dim=1)
    mid = grid[:-1] + 0.5 * (grid[1:] - grid[:-1])
    return torch.stack([grid[:-1], mid, mid, grid[1:]], dim=1)


def sample(
    model: Model,
    x_init: Tensor,
    triple: Triple | str,
    interpolant: str | Interpolant,
    target: str,
    generator: torch.Generator | None = None,
    cond: Any = None,
    diffusion: str | Diffusion | None = None,
    last_step_size: float = LAST_STEP_SIZE,
    noise: Noise | None = None,
) -> SampleResult:
    """Integrate from x_init (B, ...) at t_start to the data end with `triple`; see the module docstring.

    The SDE's Gaussians come from `noise(x)` (a standard normal tensor shaped like x) when given, e.g. one
    generator per row; otherwise from `generator`.
    """
    try:
        triple = Triple.parse(triple)
    except TripleError as exc:
        raise SIPError(str(exc)) from None
    if not isinstance(x_init, Tensor) or not x_init.is_floating_point() or x_init.ndim < 1:
        raise SIPError("x_init must be a float tensor of shape (B, ...)")
    interp = get_interpolant(interpolant)
    target = check_target(target)
    diff = Diffusion.parse(diffusion)
    if triple.mode == "sde" and diff.scale == 0.0:  # w = 0: the SDE is the ODE
        triple = Triple(triple.steps, triple.solver, "ode", triple.last)
    # A policy calls sample with the same few configurations over and over: reuse their plans.
    ident = repr(interp) if type(interp) in (Linear, VP, GVP) else id(interp)
    key = (
        type(interp),
        ident,
        target,
        triple,
        diff if triple.mode == "sde" else None,
        _number(last_step_size, "last_step_size"),
        x_init.dtype,
        x_init.device,
        x_init.shape[0],
    )
    plan = _PLANS.get(key)
    if plan is None:
        ends = grid_ends(interp, target, triple.mode, triple.last, diff, last_step_size)
        plan = _Plan(interp, target, triple, diff, ends, x_init)
        with _PLANS_LOCK:  # the runtime may sample from several threads
            _PLANS[key] = plan
            while len(_PLANS) > _MAX_PLANS:
                _PLANS.pop(next(iter(_PLANS)))
    if noise is None:
        noise = functools.partial(_randn, generator=generator)
    with torch.no_grad():
        return plan.run(model, x_init, noise, cond)


_PLANS: dict[tuple[Any, ...], _Plan] = {}
_PLANS_LOCK = threading.Lock()
_MAX_PLANS = 64  # oldest first out; a plan holds (stages, B) times


class _Plan:
    """All per-time scalars of one sampling call, computed once in float64 on the whole grid.

    ODE: per stage the velocity's (c_out, c_x). SDE: per stage the data estimate's (c_out, c_x) and per
    (sub)step the exponential step's (psi, a0, a1, noise_std) (policy/sip/exponential.py).
    """

    def __init__(
        self, interp: Interpolant, target: str, triple: Triple, diff: Diffusion, ends: GridEnds, x: Tensor
    ) -> None:
        self.interp = interp  # keeps id()-keyed custom interpolants alive while their plan is cached
        self.triple = triple
        grid = time_grid(ends, triple.steps)
        h = grid[1:] - grid[:-1]  # negative: t decreases
        stage_t = stage_times(grid, triple.solver)
        times = stage_t.reshape(-1)
        if triple.last != "none":
            times = torch.cat([times, grid[-1:]])

        quantity = "data" if triple.mode == "sde" else "velocity"
        c_out, c_x = conversion(interp, target, quantity, times)
        if triple.last == "euler":
            last_out, last_x = conversion(interp, target, "velocity", grid[-1:])
        elif triple.last == "tweedie":
            last_out, last_x = conversion(interp, target, "data", grid[-1:])
        else:
            last_out = last_x = torch.zeros(0, dtype=torch.float64)
        n_stage = stage_t.shape[1]
        n_call = triple.steps * n_stage
        coeffs = [c_out[:n_call], c_x[:n_call], last_out, last_x]
        self.sub_steps: list[tuple[float, float, float, float]] = []
        if triple.mode == "sde":
            # sub-step ends: the grid, and for rk4 also the midpoints (two heun half steps per step)
            ends_t = grid if triple.solver != "rk4" else torch.stack([grid[:-1], stage_t[:, 1]], 1).reshape(-1)
            if triple.solver == "rk4":
                ends_t = torch.cat([ends_t, grid[-1:]])
            step = step_coefficients(interp, diff, ends_t[:-1], ends_t[1:])
            table = torch.stack([step.psi, step.a0, step.a1, step.noise_std], 1)
            coeffs.append(table.reshape(-1))
            self.sub_steps = [tuple(row) for row in table.tolist()]  # type: ignore[misc]
        if not torch.isfinite(torch.cat(coeffs)).all():
            # A bug in grid_ends, never the user's input: the grid touches a singular end.
            raise SIPError(f"sampler coefficients are not finite on the time grid {grid.tolist()}")
        pairs = list(zip(c_out.tolist(), c_x.tolist(), strict=True))
        self.steps = [(h_i, pairs[i * n_stage : (i + 1) * n_stage]) for i, h_i in enumerate(h.tolist())]
        # (c_out, c_x, dt) of the last step; dt = 0 - t_stop for euler.
        self.last = (
            (last_out.item(), last_x.item(), -float(grid[-1])) if triple.last != "none" else (0.0, 0.0, 0.0)
        )
        # One (B,) time tensor per stage, in x's dtype, made up front.
        batch = x.shape[0]
        self.t_model = list(times.to(x.dtype).to(x.device)[:, None].repeat(1, batch).unbind(0))

    def run(self, model: Model, x: Tensor, noise: Noise, cond: Any) -> SampleResult:
        nfe = 0
        t_iter = iter(self.t_model)
        shape = x.shape

        def field(y: Tensor, coeffs: tuple[float, float]) -> Tensor:
            nonlocal nfe
            out = model(y, next(t_iter), cond)
            nfe += 1
            if out.shape != shape:
                raise SIPError(f"the model returned shape {tuple(out.shape)}, expected {tuple(shape)}")
            c_out, c_x = coeffs
            if c_x == 0.0:
                return out if c_out == 1.0 else out * c_out
            return torch.add(out * c_out, y, alpha=c_x)

        def exp_step(y: Tensor, x0: Tensor, coeffs: tuple[float, float, float, float]) -> Tensor:
            psi, a0, _, std = coeffs  # psi y + a0 x0 + std z
            y = torch.add(y * psi, x0, alpha=a0)
            if std == 0.0:  # sigma = 0 at the step's end: nothing to draw
                return y
            z = noise(y)
            if z.shape != shape:
                raise SIPError(f"noise returned shape {tuple(z.shape)}, expected {tuple(shape)}")
            return torch.add(y, z, alpha=std)

        def exp_heun(y: Tensor, stage: list[tuple[float, float]], coeffs: tuple[float, float, float, float]) -> Tensor:
            x0 = field(y, stage[0])
            pred = exp_step(y, x0, coeffs)
            return torch.add(pred, field(pred, stage[1]) - x0, alpha=coeffs[2])

        solver = self.triple.solver
        add = torch.add  # x + alpha * y in one kernel
        if self.triple.mode == "sde":
            sub = iter(self.sub_steps)
            for _, stage in self.steps:
                if solver == "euler":
                    x = exp_step(x, field(x, stage[0]), next(sub))
                elif solver == "heun":
                    x = exp_heun(x, stage, next(sub))
                else:  # rk4: two heun half steps through the midpoint
                    x = exp_heun(x, stage[:2], next(sub))
                    x = exp_heun(x, stage[2:], next(sub))
        else:
            for h, stage in self.steps:
                if solver == "euler":
                    x = add(x, field(x, stage[0]), alpha=h)
                elif solver == "heun":
                    k1 = field(x, stage[0])
                    k2 = field(add(x, k1, alpha=h), stage[1])
                    x = add(x, k1 + k2, alpha=0.5 * h)
                else:
                    k1 = field(x, stage[0])
                    k2 = field(add(x, k1, alpha=0.5 * h), stage[1])
                    k3 = field(add(x, k2, alpha=0.5 * h), stage[2])
                    k4 = field(add(x, k3, alpha=h), stage[3])
                    # No in-place updates: a model may hand back a tensor it still owns (even its input).
                    x = add(x, add(k1 + k4, k2 + k3, alpha=2.0), alpha=h / 6.0)
        if self.triple.last == "euler":  # x + (0 - t_stop) v
            c_out, c_x, dt = self.last
            x = add(x, field(x, (c_out, c_x)), alpha=dt)
        elif self.triple.last == "tweedie":
            x = field(x, self.last[:2])
        return SampleResult(x=x, nfe=nfe)


def _number(value: Any, name: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise SIPError(f"{name} must be a number, got {value!r}") from None


def _randn(x: Tensor, generator: torch.Generator | None = None) -> Tensor:
    if generator is None or generator.device == x.device:
        return torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device)
    return torch.randn(x.shape, generator=generator, dtype=x.dtype, device=generator.device).to(x.device)
