"""The execution horizon as a triple's fourth element (T@N): the controller executes N actions per call on the
real Push-T env, NFE per episode is calls x NFE per call, the frontier grid runs at extra horizons, and the
calibration picks a label's horizon when it passes the floor at less NFE per episode."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from policy.runtime import (
    CalibrationConfig,
    ClassifierSpec,
    RolloutConfig,
    RuntimeConfigError,
    calibrate,
    run_rollouts,
)
from policy.runtime.controller import Controller, OracleSource
from policy.runtime.grouping import episode_generator, sample_group
from policy.runtime.rollout import run_episodes
from policy.triple import Triple
from tests.support.runtime import CLASSES, Scripted

# every oracle phase of Push-T, each with its own horizon, so a log tells which label made which call
ORACLE_MAPPING = {"I": "1:euler:ode@3", "N": "1:euler:ode@5", "G": "1:euler:ode@2", "S": "1:euler:ode@2",
                  "C": "2:euler:ode@4", "E": "1:euler:ode@6"}


def _env(max_steps: int):
    from policy.envs import make_env

    return make_env("pusht", max_steps=max_steps)


def test_a_fixed_triple_executes_its_horizon_per_call(policy) -> None:
    """On the real env with a 10-step limit: 3 actions a call is calls at t = 0, 3, 6, 9 (the last chunk cut by
    the limit), the default (8) is calls at 0 and 8; NFE per episode = calls x NFE per call."""
    env = _env(10)
    try:
        for triple, starts in (("1:euler:ode@3", [0, 3, 6, 9]), ("1:euler:ode", [0, 8]), ("2:heun:ode@15", [0])):
            ctl = Controller(policy, fixed=Triple.parse(triple), record_phase=False)
            (ep,) = run_episodes(ctl, [env], [100000], 0)
            n = Triple.parse(triple).actions_for(policy.config.n_action_steps)
            assert ep["log"]["t"] == starts, triple
            assert ep["log"]["actions"] == [n] * len(starts)
            assert ep["steps"] == 10 and ep["calls"] == len(starts) == math.ceil(10 / n)
            assert ep["nfe"] == ep["calls"] * Triple.parse(triple).nfe
    finally:
        env.close()


def test_each_label_executes_its_own_horizon(policy) -> None:
    """The oracle's phase picks the triple at every call; the env advances by that triple's horizon until the
    next call (the label is consulted at calls only), and the logged triple carries it."""
    from policy.triple import parse_mapping

    mapping = parse_mapping(ORACLE_MAPPING)
    env = _env(40)
    try:
        ctl = Controller(policy, source=OracleSource(), mapping=mapping)
        (ep,) = run_episodes(ctl, [env], [100001], 0)
    finally:
        env.close()
    log = ep["log"]
    ends = [*log["t"][1:], ep["steps"]]
    for t, end, label, triple, actions in zip(log["t"], ends, log["label"], log["triple"], log["actions"],
                                              strict=True):
        assert triple == str(mapping[label]) and actions == mapping[label].action_steps
        assert end - t == actions or end == ep["steps"]  # only the last chunk may be cut
    assert ep["steps"] == 40


def test_rows_that_differ_only_in_horizon_share_one_call(policy) -> None:
    """Two episodes at 1:euler:ode@3 and 1:euler:ode@12 are one batched call (batch 2); each row's actions are
    the prefix of what the same generator gives at the longer horizon."""
    envs = [_env(30), _env(30)]
    try:
        ctl = Controller(policy, fixed=Triple.parse("1:euler:ode@3"), record_phase=False)
        eps = [ctl.start(e, s, 0) for e, s in zip(envs, (100000, 100001), strict=True)]
        decisions = ctl._decide(eps)
        decisions[1].triple = Triple.parse("1:euler:ode@12")
        chunks = ctl._sample(eps, decisions)
        assert [len(c) for c in chunks] == [3, 12] and [d.batch for d in decisions] == [2, 2]
        obs = ctl._obs_batch(eps[:1])
        alone = sample_group(policy, obs, "1:euler:ode", [episode_generator(0, 100000)], action_steps=12)
        np.testing.assert_allclose(chunks[0], alone.actions[0][:3], atol=1e-3)
    finally:
        for e in envs:
            e.close()


def test_the_frontier_grid_runs_at_extra_horizons() -> None:
    from policy.runtime.modes import FRONTIER_GRID, parse_modes

    names = [m.name for m in parse_modes("frontier", [], [12])]
    assert names[0] == "max" and len(names) == 1 + 2 * len(FRONTIER_GRID)
    assert "fixed:10:euler:ode:euler" in names and "fixed:10:euler:ode:euler@12" in names
    assert [m.name for m in parse_modes("frontier", [])] == names[: 1 + len(FRONTIER_GRID)]  # the default: as before


def test_rollout_reports_calls_and_nfe_per_episode_for_horizon_modes(ckpt: Path) -> None:
    res = run_rollouts(RolloutConfig(env="pusht", modes="max,fixed:1:euler:ode,fixed:1:euler:ode@4",
                                     episodes=2, vector=2, max_steps=16, max_triple="2:euler:ode",
                                     record_phase=False), str(ckpt))
    modes = res["summary"]["modes"]
    for name, s in modes.items():
        eps = res["modes"][name]["episodes"]
        assert s["calls_per_episode"] == sum(e["calls"] for e in eps) / len(eps)
        assert s["nfe_per_episode"] == pytest.approx(s["calls_per_episode"] * s["nfe_per_call"])
        assert s["actions_per_call"] == sum(e["steps"] for e in eps) / sum(e["calls"] for e in eps)
    # 16 steps: 2 calls at the default 8 actions, 4 at 4 (unless an episode ends early)
    assert modes["fixed:1:euler:ode:none"]["calls_per_episode"] <= 2 < modes["fixed:1:euler:ode:none@4"][
        "calls_per_episode"] <= 4
    cand = {c["mode"] for c in res["summary"]["frontier"]["candidates"]}
    assert "fixed:1:euler:ode:none@4" in cand


def test_matched_horizon_is_the_references_mean_actions_per_call() -> None:
    from policy.runtime.modes import matched_horizon
    from policy.runtime.shards import reference_stats

    assert matched_horizon(10, 40, 8) == 4 and matched_horizon(3, 4 + 4 + 8, 8) == 5  # 5.33: the nearest
    assert matched_horizon(10, 80, 8) == 0  # the policy's default is written as no horizon
    assert matched_horizon(0, 0, 8) == 0 and matched_horizon(5, None, 8) == 0
    eps = [{"calls": 2, "nfe": 2, "labels": {"I": 2}, "log": {"actions": [3, 5]}},
           {"calls": 1, "nfe": 4, "labels": {"C": 1}, "log": {"actions": [4]}}]
    assert reference_stats(eps) == {"labels": {"C": 1, "I": 2}, "calls": 3, "nfe": 6, "actions": 12}
    assert reference_stats([*eps, {"calls": 1, "nfe": 1, "labels": {}}])["actions"] is None


def test_matched_runs_at_the_horizon_its_reference_ran(ckpt: Path) -> None:
    """A mapping with a horizon per label: the oracle's calls execute 2..6 actions; matched takes the triple
    nearest the oracle's NFE per call (the mapping's horizons stripped) at the oracle's mean actions per call,
    so the two make about as many calls per episode and their NFE per episode compares."""
    res = run_rollouts(RolloutConfig(env="pusht", modes="oracle,matched", mapping=ORACLE_MAPPING, episodes=2,
                                     vector=2, max_steps=24), str(ckpt))
    oracle = res["modes"]["oracle"]
    calls = sum(e["calls"] for e in oracle["episodes"])
    actions = sum(sum(e["log"]["actions"]) for e in oracle["episodes"])
    matched = res["modes"]["matched:oracle"]
    assert matched["reference_actions_per_call"] == pytest.approx(actions / calls)
    triple = Triple.parse(matched["triple"])
    assert triple.action_steps == round(actions / calls) != 8, matched["triple"]
    assert all(n == triple.action_steps for e in matched["episodes"] for n in e["log"]["actions"])


def test_horizons_beyond_the_checkpoint_are_refused_before_any_episode(ckpt: Path) -> None:
    base = {"env": "pusht", "episodes": 1, "max_steps": 4}
    for extra, match in (({"modes": "fixed:1:euler:ode@16"}, "modes: 1:euler:ode:none@16 executes 16 actions"),
                         ({"modes": "max", "mapping": {**ORACLE_MAPPING, "C": "2:euler:ode@20"}},
                          "mapping: entry 'C': 2:euler:ode:none@20 executes 20"),
                         ({"modes": "max", "max_triple": "3:euler:ode@99"}, "max_triple")):
        with pytest.raises(RuntimeConfigError, match=match):
            run_rollouts({**base, **extra}, str(ckpt))
    with pytest.raises(RuntimeConfigError, match="at most 15"):
        run_rollouts({**base, "modes": "fixed:1:euler:ode@16"}, str(ckpt))
    with pytest.raises(RuntimeConfigError, match="mapping"):
        RolloutConfig.parse({"mapping": {"I": "1:euler:ode@0"}})
    with pytest.raises(RuntimeConfigError, match="frontier_action_steps"):
        RolloutConfig.parse({"frontier_action_steps": [4, 4]})


def test_calibration_picks_a_longer_horizon_when_it_saves_nfe(ckpt: Path) -> None:
    """A tiny calibration on the real env whose classifier always says C: the random policy never succeeds, so
    every whole mapping passes the floor; C at 12 actions a call (2 calls for 24 steps instead of 3 at the
    default 8) is kept, C at 4 (6 calls) is not. Bounded: one whole run per produced label and horizon."""
    clf = Scripted(CLASSES, [[0.0, 0.0, 1.0, 0.0]])
    spec = ClassifierSpec("always-c", clf, dict.fromkeys(CLASSES, "1:euler:ode"))
    common = {"env": "pusht", "seed": 300000, "episodes": 2, "vector": 2, "max_steps": 24, "grid": ["1:euler:ode"],
              "search_triples": False, "flat": False, "max_triple": "2:euler:ode"}
    out = calibrate(CalibrationConfig(**common, horizons=[12]), str(ckpt), spec)
    (step,) = out["horizons"]  # only C was produced
    assert step["label"] == "C" and step["passed"] and step["cheaper"] and step["kept"]
    assert step["to"] == "1:euler:ode:none@12" and out["mapping"]["C"] == "1:euler:ode:none@12"
    assert out["mapping"]["I"] == "1:euler:ode:none"  # never produced: not tried
    assert out["combined"]["calls_per_episode"] == 2 and step["nfe_per_episode"] == 2
    assert out["labels"]["C"]["chosen"] == "1:euler:ode:none@12"
    shorter = calibrate(CalibrationConfig(**common, horizons=[4]), str(ckpt), spec)
    (step,) = shorter["horizons"]
    assert step["passed"] and not step["cheaper"] and not step["kept"] and step["nfe_per_episode"] == 6
    assert shorter["mapping"]["C"] == "1:euler:ode:none" and shorter["combined"]["calls_per_episode"] == 3


def test_calibration_horizon_settings_are_checked(ckpt: Path) -> None:
    with pytest.raises(RuntimeConfigError, match="horizons"):
        CalibrationConfig.parse({"horizons": [12], "verify": False})
    with pytest.raises(RuntimeConfigError, match="horizons: 40 actions per call"):
        calibrate(CalibrationConfig(env="pusht", mapping=ORACLE_MAPPING, episodes=1, max_steps=4, horizons=[40]),
                  str(ckpt))
    assert CalibrationConfig.parse({"horizons": "12,4"}).horizons == [12, 4]
