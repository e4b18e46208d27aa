"""Mapping calibration: the search rule, and a real calibration run returning a valid mapping."""

from __future__ import annotations

from pathlib import Path

import pytest

from policy.runtime import CalibrationConfig, ClassifierSpec, RuntimeConfigError, calibrate, search_label
from policy.runtime.calibration import _candidates
from policy.triple import Triple, parse_mapping
from tests.runtime.conftest import MAPPING

GRID = ["1:euler:ode:none", "2:euler:ode:none", "2:heun:ode:none", "3:euler:sde:none"]


def test_search_takes_the_cheapest_candidate_within_tolerance() -> None:
    cands = [Triple.parse(t) for t in ["1:euler:ode", "5:euler:ode", "10:euler:ode", "10:heun:ode"]]
    success = {1: 0.60, 5: 0.78, 10: 0.84, 20: 0.86}  # NFE -> success rate on the validation seeds

    def evaluate(t: Triple) -> dict:
        return {"success_rate": success[t.nfe], "n_success": int(50 * success[t.nfe]), "episodes": 50}

    pick, tried = search_label(cands, evaluate, floor=0.86 - 0.02)
    assert pick == Triple.parse("10:euler:ode") and [r["nfe"] for r in tried] == [1, 5, 10]
    assert [r["within_tolerance"] for r in tried] == [False, False, True]
    none, tried = search_label(cands, evaluate, floor=0.9)
    assert none is None and len(tried) == 4


def test_candidates_are_cheaper_than_max_and_sorted() -> None:
    grid = [Triple.parse(t) for t in ["10:heun:sde:tweedie", "5:euler:ode", "1:euler:sde", "1:euler:ode", "3:rk4:ode"]]
    out = _candidates(grid, Triple.parse("2:euler:ode"), Triple.parse("10:heun:ode"))
    # 10 Heun SDE steps with Tweedie cost 21 NFE, more than the max (20): left out; the base is added
    assert [str(t) for t in out] == ["1:euler:ode:none", "1:euler:sde:none", "2:euler:ode:none", "5:euler:ode:none",
                                     "3:rk4:ode:none"]


def test_calibration_returns_a_valid_mapping(ckpt: Path, cnn_spec: ClassifierSpec) -> None:
    progress: list[float] = []
    out = calibrate(CalibrationConfig(env="pusht", ckpt=str(ckpt), classifier=cnn_spec, grid=GRID, seed=300000,
                                      episodes=2, vector=2, max_steps=16, tolerance=0.05),
                    progress=lambda f, m: progress.append(f))
    mapping = parse_mapping(out["mapping"])
    assert set(mapping) == set(cnn_spec.mapping)
    max_t = Triple.parse(out["max_triple"])
    assert max_t == Triple.parse(MAPPING["C"])
    floor = out["baseline"]["success_rate"] - 0.05
    for label, ev in out["labels"].items():
        assert mapping[label].nfe <= max_t.nfe and ev["chosen"] == str(mapping[label])
        if ev["observed_calls"] == 0:
            assert ev["tried"] == [] and ev["chosen"] == str(Triple.parse(MAPPING[label]))
        else:
            # tried cheapest first and stopped at the first one within the tolerance (or kept max)
            nfes = [r["nfe"] for r in ev["tried"]]
            assert nfes == sorted(nfes) and all(not r["within_tolerance"] for r in ev["tried"][:-1])
            last = ev["tried"][-1]
            assert (last["within_tolerance"] and last["n_success"] >= last["needed_successes"] >= floor * 2
                    ) or ev["chosen"] == str(max_t)
            assert all(r["episodes"] <= 2 for r in ev["tried"])
    assert sum(ev["observed_calls"] for ev in out["labels"].values()) > 0
    assert out["combined"] is not None and out["seeds"]["validation"] == [300000, 300001]
    assert progress[-1] == 1.0


def test_trials_stop_once_their_verdict_is_certain(policy) -> None:
    """Oracle labels, 4 validation episodes: a random tiny policy never succeeds, so S = 0 and any candidate
    passes without a single episode; the all-max baseline and the final check run every episode."""
    out = calibrate(CalibrationConfig(env="pusht", policy=policy, mapping=MAPPING, grid=GRID[:2], seed=500000,
                                      episodes=4, vector=2, max_steps=8))
    assert out["baseline"]["episodes"] == 4 and out["baseline"]["success_rate"] == 0.0
    assert out["combined"]["episodes"] == 4
    for ev in out["labels"].values():
        for r in ev["tried"]:
            assert r["episodes"] == 0 and r["success_rate"] is None and r["within_tolerance"]


def test_calibration_with_oracle_labels_and_seed_checks(policy) -> None:
    base = {"env": "pusht", "policy": policy, "mapping": MAPPING, "grid": GRID[:2], "episodes": 1, "vector": 1,
            "max_steps": 8, "verify": False}
    out = calibrate(CalibrationConfig(**base, seed=400000))
    assert out["label_source"] == "oracle" and out["combined"] is None
    parse_mapping(out["mapping"])
    with pytest.raises(RuntimeConfigError, match="overlap the test seeds"):
        calibrate(CalibrationConfig(**base, seed=100010))
    with pytest.raises(RuntimeConfigError, match="tolerance"):
        calibrate(CalibrationConfig(**base, seed=400000, tolerance=1.5))
