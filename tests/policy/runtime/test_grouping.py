"""Batched grouping: a grouped call returns what one-by-one calls return, for the same per-episode seeds."""

from __future__ import annotations

import numpy as np
import pytest

from policy.runtime import Controller, episode_generator, group_by_triple, sample_group
from policy.triple import Triple
from tests.support.policy import tiny_policy

SDE_TRIPLES = ["3:euler:sde:none", "2:euler:sde:euler", "3:heun:sde:tweedie", "2:heun:sde:none",
               "2:rk4:sde:euler", "1:rk4:sde:tweedie"]


@pytest.mark.parametrize("interpolant,target", [("linear", "velocity"), ("vp", "noise"), ("gvp", "score")])
def test_single_row_equals_policy_act_exactly(interpolant: str, target: str) -> None:
    """The runtime's per-row SDE loop draws and computes what policy.sip's sampler does for a batch of one."""
    policy = tiny_policy(interpolant=interpolant, target=target)
    obs = np.random.default_rng(0).uniform(0, 512, (3, 2, 18)).astype(np.float32)
    for triple in [*SDE_TRIPLES, "4:heun:ode:euler", "1:euler:ode:none", "2:rk4:ode:tweedie"]:
        for j in range(3):
            expected, nfe = policy.act(obs[j:j + 1], triple, episode_generator(7, j))
            got = sample_group(policy, obs[j:j + 1], triple, [episode_generator(7, j)])
            np.testing.assert_array_equal(got.actions, expected)
            assert got.nfe == nfe == Triple.parse(triple).nfe


def test_grouped_call_matches_one_by_one() -> None:
    policy = tiny_policy()
    n = 6
    obs = np.random.default_rng(1).uniform(0, 512, (n, 2, 18)).astype(np.float32)
    for triple in ["3:heun:sde:tweedie", "5:euler:ode:none"]:
        one = np.concatenate([policy.act(obs[j:j + 1], triple, episode_generator(0, 100 + j))[0] for j in range(n)])
        group = sample_group(policy, obs, triple, [episode_generator(0, 100 + j) for j in range(n)])
        # equal up to float32 rounding of a batched network (actions are in pixels of a 512 px world)
        np.testing.assert_allclose(group.actions, one, rtol=0, atol=2e-3)
        assert group.actions.shape == (n, policy.config.n_action_steps, 2)
    # the noise really is per episode: other seeds give other actions
    other = sample_group(policy, obs, "3:heun:sde:tweedie", [episode_generator(1, 100 + j) for j in range(n)])
    assert np.abs(other.actions - one).max() > 1.0


def test_generators_differ_by_inference_seed_and_env_seed() -> None:
    a = episode_generator(0, 100000).initial_seed()
    assert a == episode_generator(0, 100000).initial_seed()
    assert len({a, episode_generator(1, 100000).initial_seed(), episode_generator(0, 100001).initial_seed()}) == 3


def test_group_by_triple_keeps_first_seen_order() -> None:
    t1, t2 = Triple.parse("1:euler:ode"), Triple.parse("10:heun:sde:tweedie")
    assert group_by_triple([t2, t1, t2, t1, t1]) == {t2: [0, 2], t1: [1, 3, 4]}


def test_controller_groups_mixed_triples_like_single_calls() -> None:
    """A control step with episodes on three triples: one call per triple, each row as if it ran alone."""
    from policy.envs import make_env
    from policy.runtime.controller import RandomSource

    policy = tiny_policy()
    mapping = {"I": Triple.parse("1:euler:ode"), "N": Triple.parse("2:heun:ode"), "C": Triple.parse("3:heun:sde:tweedie")}
    ctl = Controller(policy, source=RandomSource({"I": 1, "N": 1, "C": 1}), mapping=mapping)
    envs = [make_env("pusht") for _ in range(7)]
    eps = [ctl.start(env, 500 + i, 3) for i, env in enumerate(envs)]
    chunks = ctl.step(eps)
    triples = {ep.log["triple"][0] for ep in eps}
    assert len(triples) >= 2
    for ep, chunk in zip(eps, chunks, strict=True):
        triple = ep.log["triple"][0]
        assert ep.log["batch"][0] == sum(e.log["triple"][0] == triple for e in eps)
        obs = np.stack(ep.history["state"])[None]
        alone, nfe = policy.act(obs, triple, episode_generator(3, ep.seed))
        np.testing.assert_allclose(chunk, alone[0], rtol=0, atol=2e-3)
        assert ep.log["nfe"][0] == nfe == mapping[ep.log["label"][0]].nfe
    for env in envs:
        env.close()


def test_each_decision_is_one_row_of_the_stored_log() -> None:
    """A Decision becomes one entry of every LOG_KEYS list, in the form the result JSON keeps (rounded
    confidence, the triple as its string, sim_s left for the rollout loop)."""
    from policy.runtime.controller import LOG_KEYS, Decision

    decision = Decision(12, Triple.parse("5:euler:ode@4"), label="N", raw_label="I", confidence=0.123456,
                        fallback=True, phase="N", nfe=5, actions=4, batch=2, frame_s=0.5, classifier_s=0.25,
                        policy_s=1.0)
    row = decision.log_row()
    assert tuple(row) == LOG_KEYS
    assert row == {"t": 12, "label": "N", "raw_label": "I", "confidence": 0.1235, "fallback": True,
                   "escalated": False, "phase": "N", "triple": "5:euler:ode:none@4", "nfe": 5, "actions": 4, "batch": 2,
                   "frame_s": 0.5, "classifier_s": 0.25, "policy_s": 1.0, "sim_s": 0.0}
    assert Decision(0, Triple.parse("1:euler:ode")).log_row()["confidence"] is None
