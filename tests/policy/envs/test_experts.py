"""Scripted experts: Push-T success, variety across episodes, taking over from a foreign state (DAgger)."""

from __future__ import annotations

import numpy as np
import pytest

from policy.envs import TaskError, make_env, pack_privileged, unpack_privileged
from policy.experts import make_expert
from policy.experts.pusht_expert import PushTExpert


def _run(env, expert, max_steps: int = 300) -> bool:
    for _ in range(max_steps):
        _, _, done, info = env.step(expert.act(env))
        if done:
            return bool(info["success"])
    return False


def test_pusht_expert_solves_five_seeds(pusht) -> None:
    expert = make_expert("pusht", 0)
    lengths = []
    for seed in range(5):
        pusht.reset(seed)
        expert.reset(seed)
        assert _run(pusht, expert), f"seed {seed}: coverage {pusht.privileged()['coverage'][0]:.3f}"
        lengths.append(pusht.t)
    assert max(lengths) < 300


def test_pusht_expert_varies_its_first_contact_for_the_same_state(pusht) -> None:
    """Same start state, different expert seeds: different contact points and often different edges."""
    expert = PushTExpert(0)
    edges, points = set(), []
    for es in range(8):
        pusht.reset(0)
        expert.reset(100 + es)
        expert.act(pusht)
        edge, local = expert.first_contact
        edges.add(edge)
        points.append(local)
    pts = np.array(points)
    assert len({tuple(np.round(p)) for p in pts}) >= 4
    assert len(edges) >= 2
    assert np.linalg.norm(pts - pts.mean(0), axis=1).mean() > 5.0


def test_pusht_expert_paths_differ_between_episodes(pusht) -> None:
    expert = PushTExpert(0)
    tracks = []
    for es in range(3):
        pusht.reset(4)
        expert.reset(es)
        xs = []
        for _ in range(25):
            pusht.step(expert.act(pusht))
            xs.append(pusht.privileged()["agent_pos"].copy())
        tracks.append(np.array(xs))
    gaps = [np.abs(tracks[i] - tracks[j]).max() for i in range(3) for j in range(i + 1, 3)]
    assert min(gaps) > 5.0


def test_pusht_expert_takes_over_from_a_foreign_state(pusht) -> None:
    """DAgger: a state the expert never planned for (the disk teleported mid-episode)."""
    pusht.reset(6)
    other = make_expert("pusht", 1)
    for _ in range(40):
        pusht.step(other.act(pusht))
    p = unpack_privileged("pusht", pusht.sim_state())
    p["agent_pos"][:] = (470.0, 40.0)
    p["agent_vel"][:] = (30.0, -20.0)
    pusht.restore(pack_privileged("pusht", p))
    assert not pusht.success
    fresh = make_expert("pusht", 2)
    assert _run(pusht, fresh, 300 - pusht.t + 120)


def test_pusht_expert_acts_in_bounds(pusht) -> None:
    expert = make_expert("pusht", 3)
    pusht.reset(3)
    for _ in range(30):
        a = expert.act(pusht)
        assert a.shape == (2,) and a.dtype == np.float32 and np.all((a >= 0) & (a <= 512))
        pusht.step(a)


def test_unknown_expert() -> None:
    with pytest.raises(TaskError, match="no scripted expert"):
        make_expert("cartpole")


def test_lift_expert_randomness_differs_per_seed() -> None:
    a, b = make_expert("lift", 0), make_expert("lift", 1)
    assert (a.hover_h, a.gain) != (b.hover_h, b.gain)
    a.reset(1)
    assert (a.hover_h, a.gain) == (b.hover_h, b.gain)


def test_make_env_gives_independent_simulators() -> None:
    a, b = make_env("pusht"), make_env("pusht")
    a.reset(0)
    b.reset(1)
    a.step([0.0, 0.0])
    assert b.t == 0


def test_pusht_expert_is_deterministic_per_seed() -> None:
    runs = []
    for _ in range(2):
        env, expert = make_env("pusht"), make_expert("pusht", 0)
        env.reset(12)
        expert.reset(5)
        acts = []
        for _ in range(30):
            acts.append(expert.act(env))
            env.step(acts[-1])
        runs.append(np.stack(acts))
    np.testing.assert_array_equal(runs[0], runs[1])
