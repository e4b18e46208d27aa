"""The fixed-budget frontier: the frontier mode expands to the grid, the summary names the cheapest uniform
budget within 2 points of max, and adaptive is compared with it on the same episodes."""

from __future__ import annotations

from pathlib import Path

import pytest

from policy.runtime import (
    FRONTIER_GRID,
    ClassifierSpec,
    RolloutConfig,
    RuntimeConfigError,
    frontier_table,
    modes_csv,
    parse_modes,
    run_rollouts,
    summarise,
)


def _episode(seed: int, success: bool, calls: int, nfe_per_call: int, sample_seed: int = 0) -> dict:
    log = {k: [None] * calls for k in ("label", "raw_label", "phase")}
    log |= {"triple": ["t"] * calls, "fallback": [False] * calls}
    return {"seed": seed, "sample_seed": sample_seed, "success": success, "max_coverage": None, "steps": 8 * calls,
            "calls": calls, "nfe": calls * nfe_per_call, "policy_s": 0.01 * calls * nfe_per_call,
            "classifier_s": 0.0, "frame_s": 0.0, "sim_s": 0.1, "log": log}


def _mode(name: str, kind: str, successes: list[bool], nfe_per_call: int, calls: int = 10,
          triple: str | None = None) -> dict:
    return {"name": name, "kind": kind, "title": name, "triple": triple,
            "episodes": [_episode(100000 + i, ok, calls, nfe_per_call) for i, ok in enumerate(successes)]}


def _result(*modes: dict) -> dict:
    result = {"env": "pusht", "modes": {m["name"]: m for m in modes}, "order": [m["name"] for m in modes]}
    result["summary"] = summarise(result)
    return result


def test_frontier_is_the_cheapest_uniform_budget_within_two_points() -> None:
    n = 100
    ok = lambda k: [i >= k for i in range(n)]  # noqa: E731 - k failures out of n
    res = _result(
        _mode("max", "max", ok(5), 201, triple="100:heun:sde:tweedie"),           # 95%
        _mode("cheap", "fixed", ok(9), 3, triple="2:euler:ode:euler"),            # 91%: -4 points, out
        _mode("mid", "fixed", ok(6), 11, triple="10:euler:ode:euler"),            # 94%: -1 point, in
        _mode("dear", "fixed", ok(5), 26, triple="25:euler:ode:euler"),           # 95%, dearer
        _mode("adaptive", "adaptive", ok(5), 5, calls=12),
    )
    front = res["summary"]["frontier"]
    assert front["mode"] == "mid"
    assert front["tolerance_points"] == 2.0
    assert {c["mode"]: c["within"] for c in front["candidates"]} == {"max": True, "cheap": False, "mid": True,
                                                                     "dear": True}
    assert [c["mode"] for c in front["candidates"]] == ["cheap", "mid", "dear", "max"]  # cheapest first
    vf = res["summary"]["modes"]["adaptive"]["vs_frontier"]
    assert vf["nfe_per_episode"] == pytest.approx(110 / 60)  # frontier 10 calls x 11 NFE, adaptive 12 x 5
    assert vf["paired"]["pairs"] == n and vf["paired"]["diff_points"] == pytest.approx(1.0)
    assert "vs_frontier" not in res["summary"]["modes"]["mid"]  # uniform budgets are the frontier's candidates
    table = frontier_table(res)
    assert "Frontier: **mid**" in table and "| adaptive | 95.0% |" in table
    header, *rows = modes_csv(res).splitlines()
    cols = header.split(",")
    by_name = {r.split(",")[0]: dict(zip(cols, r.split(","), strict=True)) for r in rows}
    assert by_name["mid"]["is_frontier"] == "1" and by_name["max"]["is_frontier"] == "0"
    assert float(by_name["adaptive"]["nfe_fold_vs_frontier"]) == pytest.approx(110 / 60)


def test_max_is_the_frontier_when_nothing_cheaper_holds_up() -> None:
    res = _result(_mode("max", "max", [True] * 20, 201), _mode("cheap", "fixed", [False] * 20, 2))
    assert res["summary"]["frontier"]["mode"] == "max"


def test_no_frontier_without_max() -> None:
    res = _result(_mode("cheap", "fixed", [True] * 5, 2))
    assert res["summary"]["frontier"] is None
    assert "No max mode" in frontier_table(res)


def test_frontier_mode_expands_to_the_grid_with_max() -> None:
    specs = parse_modes("adaptive,frontier,fixed:5:euler:ode:euler", ["cnn"])
    names = [m.name for m in specs]
    assert names[0] == "adaptive:cnn" and "max" in names
    fixed = [m.triple for m in specs if m.kind == "fixed"]
    assert sorted(map(str, fixed)) == sorted(map(str, FRONTIER_GRID))  # the given one is not run twice
    assert len(names) == len(set(names))
    with pytest.raises(RuntimeConfigError, match="frontier takes no argument"):
        parse_modes("frontier:10:euler:ode", [])


def test_frontier_on_real_pushT_episodes(ckpt: Path, cnn_spec: ClassifierSpec) -> None:
    res = run_rollouts(RolloutConfig(env="pusht", modes="adaptive,frontier", episodes=2, seed=100000, vector=2,
                                     max_steps=8, record_phase=False), str(ckpt), [cnn_spec])
    summ = res["summary"]
    assert summ["frontier"] is not None
    assert {c["mode"] for c in summ["frontier"]["candidates"]} == {"max"} | {f"fixed:{t}" for t in FRONTIER_GRID}
    assert summ["modes"]["adaptive:cnn"]["vs_frontier"]["paired"]["pairs"] == 2


def test_time_per_control_step_is_split_by_where_it_goes() -> None:
    res = _result(_mode("max", "max", [True] * 4, 201), _mode("adaptive", "adaptive", [True] * 4, 5, calls=12))
    a = res["summary"]["modes"]["adaptive"]
    steps = 4 * 8 * 12  # 8 steps a call in _episode
    assert a["ms_per_step"]["policy"] == pytest.approx(1000 * 4 * 0.01 * 12 * 5 / steps)
    assert a["ms_per_step"]["sim"] == pytest.approx(1000 * 4 * 0.1 / steps)
    assert a["fold_vs_max"]["compute_s_frames_free"] == pytest.approx((0.01 * 10 * 201) / (0.01 * 12 * 5))
    assert "Where a control step's time goes" in frontier_table(res)
