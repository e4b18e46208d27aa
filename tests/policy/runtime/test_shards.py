"""Shards of a rollout run and of a calibration, run here one after the other and pooled: with the same grouping
inside each shard (one env at a time), the pooled result is the unsharded run, episode by episode."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from policy.runtime import (
    CalibrationConfig,
    ClassifierSpec,
    RolloutConfig,
    calibrate,
    calibration_runs,
    compare_episodes,
    plan_shards,
    pool_results,
    run_calibration_shard,
    run_rollouts,
    sharded_rollouts,
)
from policy.runtime.shards import PoolError, Shard

SETTINGS = {"env": "pusht", "modes": "max,min,adaptive,oracle,random,matched", "episodes": 3, "seed": 100000,
            "inference_seeds": [0, 1], "vector": 1, "max_steps": 24}


def test_shards_cover_every_episode_once() -> None:
    assert plan_shards(100, 5, [0], 2) == [Shard(0, 100, 3, (0,)), Shard(1, 103, 2, (0,))]
    shards = plan_shards(100, 2, [0, 1, 2], 4)  # fewer env seeds than shards: the inference seeds split too
    pairs = [(s, e) for sh in shards for s in sh.inference_seeds for e in range(sh.seed, sh.seed + sh.episodes)]
    assert sorted(pairs) == [(s, e) for s in (0, 1, 2) for e in (100, 101)] and len(shards) == 4
    assert len(plan_shards(100, 3, [0], 8)) == 3  # never more shards than episodes
    with pytest.raises(ValueError):
        plan_shards(100, 3, [0], 0)


def _local(ckpt: Path, specs: list[ClassifierSpec], calls: list[tuple[int, str]]):  # type: ignore[no-untyped-def]
    def run(tasks):  # type: ignore[no-untyped-def]
        out = []
        for cfg, phase, refs in tasks:
            calls.append((cfg.seed, phase))
            out.append(run_rollouts(cfg, str(ckpt), specs, phase=phase, references=refs))
        return out

    return run


def test_pooled_shards_equal_the_unsharded_run_episode_by_episode(ckpt: Path, cnn_spec: ClassifierSpec) -> None:
    cfg = RolloutConfig(**SETTINGS)
    whole = run_rollouts(cfg, str(ckpt), [cnn_spec])
    calls: list[tuple[int, str]] = []
    pooled = sharded_rollouts(cfg, 3, _local(ckpt, [cnn_spec], calls))
    # base phase on every shard, then random and matched from the pooled adaptive counts
    assert calls == [(100000, "base"), (100001, "base"), (100002, "base"),
                     (100000, "derived"), (100001, "derived"), (100002, "derived")]
    assert pooled["order"] == whole["order"] and pooled["seeds"] == whole["seeds"]
    diff = compare_episodes(whole, pooled)
    assert diff["identical"], json.dumps(diff)
    for name in whole["order"]:
        keys = [(e["sample_seed"], e["seed"]) for e in whole["modes"][name]["episodes"]]
        assert [(e["sample_seed"], e["seed"]) for e in pooled["modes"][name]["episodes"]] == keys
        a, b = whole["summary"]["modes"][name], pooled["summary"]["modes"][name]
        for k in ("episodes", "n_success", "nfe_total", "calls", "label_histogram", "triple", "oracle_agreement"):
            assert a[k] == b[k], (name, k)
        assert a.get("success_vs_max_paired") == b.get("success_vs_max_paired")
    assert pooled["modes"]["matched:cnn"]["triple"] == whole["modes"]["matched:cnn"]["triple"]
    assert pooled["modes"]["random:cnn"]["label_histogram"] == whole["modes"]["random:cnn"]["label_histogram"]
    assert pooled["config"]["episodes"] == 3 and pooled["config"]["inference_seeds"] == [0, 1]
    assert [s["seed"] for s in pooled["shards"]] == [100000, 100001, 100002]


def test_a_change_in_behaviour_is_seen_and_shared_episodes_are_refused(ckpt: Path) -> None:
    cfg = RolloutConfig(**{**SETTINGS, "modes": "max", "episodes": 2})
    a = run_rollouts(cfg, str(ckpt))
    b = run_rollouts(cfg.model_copy(update={"max_triple": "1:euler:ode:none"}), str(ckpt))
    b["modes"] = {"max": b["modes"]["max"]}
    diff = compare_episodes(a, b)
    assert not diff["identical"] and diff["modes"]["max"]["identical"] < diff["modes"]["max"]["episodes"]
    with pytest.raises(PoolError, match="share episodes"):
        pool_results([a, a], ["a", "b"])


def test_sharded_calibration_chooses_the_same_mapping(ckpt: Path, cnn_spec: ClassifierSpec) -> None:
    c = CalibrationConfig(env="pusht", episodes=2, inference_seeds=[0, 1], vector=1, max_steps=16,
                          grid=["1:euler:ode:none"], tolerance=0.2, flat=False)
    whole = calibrate(c, str(ckpt), cnn_spec)
    tallies: list[int] = []

    def run(tasks):  # type: ignore[no-untyped-def]
        out = []
        for cfg, mapping, need, total in tasks:
            eps = run_calibration_shard(cfg, str(ckpt), cnn_spec, mapping, need=need, total=total,
                                        on_episode=lambda recs: tallies.append(len(recs)))
            out.append(eps)
        return out

    sharded = calibrate(c, str(ckpt), cnn_spec, runs_via=calibration_runs(c, 2, run))
    assert sharded["mapping"] == whole["mapping"] and tallies
    assert sharded["baseline"]["n_success"] == whole["baseline"]["n_success"]
    assert sharded["baseline"]["label_calls"] == whole["baseline"]["label_calls"]
    assert [t.get("within_tolerance") for e in sharded["labels"].values() for t in e["tried"]] == \
        [t.get("within_tolerance") for e in whole["labels"].values() for t in e["tried"]]
    assert (sharded["combined"] or {}).get("n_success") == (whole["combined"] or {}).get("n_success")
