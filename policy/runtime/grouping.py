"""Batched adaptive inference: one sampler call per group of environments that share a triple.

Every episode owns a torch generator (`episode_generator(sample_seed, env_seed)`), and every random number
of a policy call for that episode (the initial noise, the SDE increments) comes from it. Row j of a grouped
call therefore draws exactly what `policy.act(obs_j, triple, generator_j)` draws for a batch of one, so an
episode's actions do not depend on which other episodes shared its calls, on the number of vector
environments, or on the order the episodes ran in (tests/runtime/test_grouping.py checks it).

`policy.sip.sample` takes one generator per call, so for SDE triples the integration loop is run here with
per-row increments, using the same time grid, drift coefficients and operation order as policy.sip's sampler
(tested equal to it for every SDE triple on a batch of one). ODE triples are deterministic after the
initial noise and go through `policy.sip.sample` itself.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from policy import sip as sip_lib
from policy.sip.samplers import LAST_STEP_SIZE, stage_times
from policy.triple import Triple

Tensor = torch.Tensor


def episode_generator(sample_seed: int, env_seed: int) -> torch.Generator:
    """The CPU generator of one episode: a hash of (inference seed, env seed), so episodes never share noise."""
    state = np.random.SeedSequence([int(sample_seed), int(env_seed)]).generate_state(1, np.uint64)[0]
    return torch.Generator().manual_seed(int(state))


def _randn_rows(shape: tuple[int, ...], generators: Sequence[torch.Generator], dtype: torch.dtype,
                device: torch.device) -> Tensor:
    # one row per generator, each drawn as a batch of one (what the single-env call draws)
    rows = [torch.randn((1, *shape), generator=g, dtype=dtype, device=g.device) for g in generators]
    return torch.cat(rows).to(device)


@dataclass(frozen=True)
class _SdeCoefficients:
    grid: Tensor  # float64 times of the integration steps
    times: Tensor  # float64 time of every network call, in call order
    drift: list[tuple[float, float]]  # (c_out, c_x) of the SDE drift v + k e at every call
    noise_std: list[float]  # sqrt(w(t_i) |h_i|) of step i
    last: tuple[float, float] | None  # (c_out, c_x) of the last step's quantity


_COEFFS: dict[tuple[Any, ...], _SdeCoefficients] = {}


def _sde_coefficients(triple: Triple, interpolant: Any, target: str, diffusion: Any) -> _SdeCoefficients:
    # a policy asks for the same few SDE triples over and over: compute each grid once
    key = (triple, repr(interpolant), target, str(diffusion))
    hit = _COEFFS.get(key)
    if hit is not None:
        return hit
    ends = sip_lib.grid_ends(interpolant, target, triple.mode, triple.last, diffusion, LAST_STEP_SIZE)
    grid = sip_lib.time_grid(ends, triple.steps)
    h = grid[1:] - grid[:-1]
    stage_t = stage_times(grid, triple.solver)
    times = stage_t.reshape(-1)
    v_out, v_x = sip_lib.conversion(interpolant, target, "velocity", times)
    e_out, e_x = sip_lib.conversion(interpolant, target, "noise", times)
    k = diffusion.k(interpolant, times)
    drift = list(zip((v_out + k * e_out).tolist(), (v_x + k * e_x).tolist(), strict=True))
    noise_std = torch.sqrt(diffusion.w(interpolant, grid[:-1]) * h.abs()).tolist()
    last = None
    if triple.last != "none":
        quantity = "velocity" if triple.last == "euler" else "data"
        lo, lx = sip_lib.conversion(interpolant, target, quantity, grid[-1:])
        last = (lo.item(), lx.item())
        times = torch.cat([times, grid[-1:]])
    out = _SdeCoefficients(grid, times, drift, noise_std, last)
    if len(_COEFFS) > 128:
        _COEFFS.clear()
    _COEFFS[key] = out
    return out


def _sde_sample(model: Callable[[Tensor, Tensor, Any], Tensor], x: Tensor, triple: Triple, interpolant: Any,
                target: str, diffusion: Any, generators: Sequence[torch.Generator], cond: Any) -> Tensor:
    """Reverse-time SDE integration with row j's Brownian increments drawn from generators[j]."""
    co = _sde_coefficients(triple, interpolant, target, diffusion)
    grid, times, noise_std = co.grid, co.times, co.noise_std
    h = grid[1:] - grid[:-1]
    batch = x.shape[0]
    t_model = iter(times.to(x.dtype).to(x.device)[:, None].repeat(1, batch).unbind(0))
    coeff = iter(co.drift)

    def field(y: Tensor, c: tuple[float, float] | None = None) -> Tensor:
        out = model(y, next(t_model), cond)
        c_out, c_x = next(coeff) if c is None else c
        if c_x == 0.0:
            return out if c_out == 1.0 else out * c_out
        return torch.add(out * c_out, y, alpha=c_x)

    shape = tuple(x.shape[1:])
    for i, h_i in enumerate(h.tolist()):
        if triple.solver == "euler":
            x = torch.add(x, field(x), alpha=h_i)
            x = torch.add(x, _randn_rows(shape, generators, x.dtype, x.device), alpha=noise_std[i])
            continue
        x = torch.add(x, _randn_rows(shape, generators, x.dtype, x.device), alpha=noise_std[i])
        if triple.solver == "heun":
            k1 = field(x)
            k2 = field(torch.add(x, k1, alpha=h_i))
            x = torch.add(x, k1 + k2, alpha=0.5 * h_i)
        else:
            k1 = field(x)
            k2 = field(torch.add(x, k1, alpha=0.5 * h_i))
            k3 = field(torch.add(x, k2, alpha=0.5 * h_i))
            k4 = field(torch.add(x, k3, alpha=h_i))
            x = torch.add(x, torch.add(k1 + k4, k2 + k3, alpha=2.0), alpha=h_i / 6.0)
    if co.last is not None and triple.last == "euler":  # one ODE Euler step from t_stop to 0
        x = torch.add(x, field(x, co.last), alpha=-float(grid[-1]))
    elif co.last is not None:  # tweedie: the data estimate at t_stop
        x = field(x, co.last)
    return x


@dataclass
class GroupResult:
    actions: np.ndarray  # (B, n_action_steps, A) float32, environment units
    nfe: int  # network evaluations of the call (== triple.nfe; every row costs that much)
    wall_s: float  # wall time of the whole call (encode + sample + unnormalise)


def sample_group(policy: Any, obs: Any, triple: Triple | str, generators: Sequence[torch.Generator]) -> GroupResult:
    """One batched policy call for a group of episodes that share `triple` (row j uses generators[j])."""
    triple = Triple.parse(triple)
    cfg = policy.config
    t0 = time.perf_counter()
    with torch.no_grad():
        cond = policy.encode(obs)
        if cond.shape[0] != len(generators):
            raise ValueError(f"{cond.shape[0]} observation rows but {len(generators)} generators")
        x = _randn_rows((cfg.horizon, cfg.action_dim), generators, torch.float32, cond.device)
        interpolant, diffusion = policy.sip()
        if triple.mode == "sde":
            x = _sde_sample(policy.model_fn, x, triple, interpolant, cfg.target, diffusion, generators, cond)
            nfe = triple.nfe
        else:
            result = sip_lib.sample(policy.model_fn, x, triple, interpolant, cfg.target, generator=None,
                                    cond=cond, diffusion=diffusion)
            x, nfe = result.x, int(result.nfe)
        chunk = policy.normalizer["action"].unnormalize(x.float())
        if chunk.is_cuda:
            torch.cuda.synchronize(chunk.device)
        chunk = chunk.cpu().numpy().astype(np.float32)
    wall = time.perf_counter() - t0
    start = cfg.first_action
    return GroupResult(chunk[:, start:start + cfg.n_action_steps], nfe, wall)


def group_by_triple(triples: Sequence[Triple]) -> dict[Triple, list[int]]:
    """Row indices per distinct triple, in first-seen order (the order the calls are made in)."""
    groups: dict[Triple, list[int]] = {}
    for i, t in enumerate(triples):
        groups.setdefault(t, []).append(i)
    return groups
