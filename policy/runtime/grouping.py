"""Batched adaptive inference: one sampler call per group of environments that share a triple.

Every episode owns a torch generator (`episode_generator(sample_seed, env_seed)`), and every random number
of a policy call for that episode (the initial noise, the SDE increments) comes from it. Row j of a grouped
call therefore draws exactly what `policy.act(obs_j, triple, generator_j)` draws for a batch of one, so an
episode's actions do not depend on which other episodes shared its calls, on the number of vector
environments, or on the order the episodes ran in (tests/policy/runtime/test_grouping.py checks it).

SDE triples pass `policy.sip.sample` a `noise` function that draws row j's Gaussians from generators[j] (as a
batch of one), so the grouped call runs the library's own integration (tested equal to one-by-one calls for
every SDE triple on a batch of one). ODE triples are deterministic after the initial noise.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from policy import sip as sip_lib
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


@dataclass
class GroupResult:
    actions: np.ndarray  # (B, action_steps, A) float32, environment units
    nfe: int  # network evaluations of the call (== triple.nfe; every row costs that much)
    wall_s: float  # wall time of the whole call (encode + sample + unnormalise)


def sample_group(policy: Any, obs: Any, triple: Triple | str, generators: Sequence[torch.Generator],
                 action_steps: int | None = None) -> GroupResult:
    """One batched policy call for a group of episodes that share `triple` (row j uses generators[j]).

    The call returns `action_steps` actions per row (default: the triple's horizon, else the policy's
    n_action_steps). The whole chunk is sampled whatever that number, so rows that execute different
    horizons can share one call and each keeps a prefix of its own chunk."""
    triple = Triple.parse(triple)
    cfg = policy.config
    n = int(action_steps or triple.actions_for(cfg.n_action_steps))
    if not 1 <= n <= cfg.horizon - cfg.first_action:
        raise ValueError(f"{n} actions per call: this policy predicts {cfg.horizon - cfg.first_action} from the "
                         f"current step (horizon {cfg.horizon}, {cfg.n_obs_steps} observed steps)")
    t0 = time.perf_counter()
    with torch.no_grad():
        cond = policy.encode(obs)
        if cond.shape[0] != len(generators):
            raise ValueError(f"{cond.shape[0]} observation rows but {len(generators)} generators")
        x = _randn_rows((cfg.horizon, cfg.action_dim), generators, torch.float32, cond.device)
        interpolant, diffusion = policy.sip()
        def noise(y: Tensor) -> Tensor:
            return _randn_rows(tuple(y.shape[1:]), generators, y.dtype, y.device)

        result = sip_lib.sample(policy.model_fn, x, triple, interpolant, cfg.target, generator=None,
                                cond=cond, diffusion=diffusion, noise=noise)
        x, nfe = result.x, int(result.nfe)
        chunk = policy.normalizer["action"].unnormalize(x.float())
        if chunk.is_cuda:
            torch.cuda.synchronize(chunk.device)
        chunk = chunk.cpu().numpy().astype(np.float32)
    wall = time.perf_counter() - t0
    start = cfg.first_action
    return GroupResult(chunk[:, start:start + n], nfe, wall)


def group_by_triple(triples: Sequence[Triple]) -> dict[Triple, list[int]]:
    """Row indices per distinct sampler triple (the horizon stripped: rows that differ only in how many
    actions they execute share a call), in first-seen order (the order the calls are made in)."""
    groups: dict[Triple, list[int]] = {}
    for i, t in enumerate(triples):
        groups.setdefault(t.sampler, []).append(i)
    return groups
