"""Mapping calibration: the search rule, and a real calibration run returning a valid mapping."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pytest

from policy.runtime import CalibrationConfig, ClassifierSpec, RuntimeConfigError, calibrate, search_label
from policy.runtime.calibration import _backoff_steps, _candidates, back_off, floor_of
from policy.triple import Triple, parse_mapping
from tests.support.runtime import CLASSES, MAPPING, Scripted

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
    out = calibrate(CalibrationConfig(env="pusht", grid=GRID, seed=300000, episodes=2, vector=2, max_steps=16,
                                      tolerance=0.05, flat=False), str(ckpt), cnn_spec,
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
    # the whole mapping that is returned passed (after any back-off steps) on the validation seeds
    assert out["combined"]["passed"] and out["combined"]["success_rate"] >= floor - 1e-9
    assert isinstance(out["backoff"], list)
    # progress rises with every run (runs done / runs done + runs still expected) and ends at 1
    assert progress == sorted(progress) and progress[-1] == 1.0 and max(progress[:-1]) < 1.0
    assert progress[0] == 1 / (1 + len(out["labels"]) + 1)  # after the all-max run: one per label + verify left


def test_trials_stop_once_their_verdict_is_certain(policy) -> None:
    """Oracle labels, 4 validation episodes: a random tiny policy never succeeds, so S = 0 and any candidate
    passes without a single episode; the all-max baseline and the final check run every episode."""
    out = calibrate(CalibrationConfig(env="pusht", mapping=MAPPING, grid=GRID[:2], seed=500000, episodes=4, vector=2,
                                      max_steps=8), policy)
    assert out["baseline"]["episodes"] == 4 and out["baseline"]["success_rate"] == 0.0
    assert out["combined"]["episodes"] == 4
    for ev in out["labels"].values():
        for r in ev["tried"]:
            assert r["episodes"] == 0 and r["success_rate"] is None and r["within_tolerance"]


def test_calibration_with_oracle_labels_and_seed_checks(policy) -> None:
    base = {"env": "pusht", "mapping": MAPPING, "grid": GRID[:2], "episodes": 1, "vector": 1,
            "max_steps": 8, "verify": False}
    out = calibrate(CalibrationConfig(**base, seed=400000), policy)
    assert out["label_source"] == "oracle" and out["combined"] is None and out["backoff"] is None
    parse_mapping(out["mapping"])
    with pytest.raises(RuntimeConfigError, match="overlap the test seeds"):
        CalibrationConfig(**base, seed=100010)
    with pytest.raises(RuntimeConfigError, match="tolerance"):
        CalibrationConfig(**base, seed=400000, tolerance=1.5)
    with pytest.raises(RuntimeConfigError, match="mapping: give a base mapping"):
        calibrate(CalibrationConfig(**{**base, "mapping": None}, seed=400000), policy)  # oracle labels need one


def _kept(steps):
    return [(s["label"], s["to"]) for s in steps if s["kept"]]


def test_back_off_keeps_the_cheapest_step_that_passes() -> None:
    """The per-label search can choose savings that fail together: a back-off round tries each label's next
    rung (chosen -> base -> max without a grid), least added compute first, and keeps the first that passes."""
    t = Triple.parse
    max_t = t("100:heun:sde:tweedie")
    base = {"I": t("1:euler:ode"), "N": t("5:euler:ode"), "C": max_t, "E": t("1:euler:ode")}
    chosen = {"I": t("1:euler:ode"), "N": t("1:euler:ode"), "C": t("5:euler:ode"), "E": t("1:euler:ode")}
    calls = {"I": 58, "N": 27, "C": 1451, "E": 9}
    runs: list[dict[str, str]] = []

    def whole(mapping, what):  # passes once N is at >= 5 NFE
        runs.append({k: str(v) for k, v in mapping.items()})
        ok = mapping["N"].nfe >= 5
        return {"success_rate": 0.5 if ok else 0.3, "n_success": 25 if ok else 15, "passed": ok, "label_calls": {}}

    result, steps = back_off(chosen, base, max_t, calls, whole)
    # added compute: N 1 -> 5 (27 x 4) is the least, passes, and ends the round: E, I and C are never tried
    assert [(s["label"], s["to"], s["kept"]) for s in steps] == [("N", "5:euler:ode:none", True)]
    assert result["passed"] and len(runs) == 2 and steps[0]["added_compute"] == 27 * 4
    assert chosen == {"I": t("1:euler:ode"), "N": t("5:euler:ode"), "C": t("5:euler:ode"), "E": t("1:euler:ode")}


def test_back_off_pays_only_for_climbs_that_win_back_successes() -> None:
    """When no step of a round passes, the one that won back the most successes is kept, not the cheapest:
    a rarely seen label whose climbs change nothing stays cheap (the old rule sent E to 25 Euler steps)."""
    t = Triple.parse
    max_t = t("100:heun:sde:tweedie")
    grid = [t(f"{n}:{m}") for n in (1, 5, 10, 25) for m in ("euler:ode", "heun:ode", "euler:sde:tweedie")]
    base = {"I": t("1:euler:ode"), "N": t("5:euler:ode"), "C": max_t, "E": t("1:euler:ode")}
    chosen = {"I": t("1:euler:ode"), "N": t("1:euler:ode"), "C": t("5:euler:ode"), "E": t("1:euler:ode")}
    calls = {"I": 58, "N": 27, "C": 1451, "E": 9}

    def whole(mapping, what):  # N >= 5 NFE wins back 7 successes, C >= 10 one more; E's NFE never matters
        k = 15 + 7 * (mapping["N"].nfe >= 5) + (mapping["C"].nfe >= 10)
        return {"success_rate": k / 50, "n_success": k, "passed": k >= 23}

    result, steps = back_off(chosen, base, max_t, calls, whole, grid)
    # round 1 tries E 1 -> 5 (36), I 1 -> 5 (232), N 1 -> 5 (108) ... in cost order: E, N, I, C; none passes, N
    # won back the most; round 2 tries E 1 -> 5, I 1 -> 5, N 5 -> 10, then C 5 -> 10 passes
    assert [(s["round"], s["label"]) for s in steps] == [
        (1, "E"), (1, "N"), (1, "I"), (1, "C"), (2, "E"), (2, "N"), (2, "I"), (2, "C")]
    assert _kept(steps) == [("N", "5:euler:ode:none"), ("C", "10:euler:ode:none")]
    assert result["passed"] and result["n_success"] == 23
    assert chosen["E"] == t("1:euler:ode") and chosen["I"] == t("1:euler:ode")
    # a triple outside the grid's families climbs straight to its base, then max
    out = back_off({"X": t("3:heun:sde:tweedie")}, {"X": t("7:heun:sde:tweedie")}, max_t, {"X": 1},
                   lambda m, w: {"passed": m["X"] == max_t, "n_success": int(m["X"] == max_t)}, grid)[1]
    assert [(s["from"], s["to"], s["passed"], s["kept"]) for s in out] == [
        ("3:heun:sde:tweedie", "7:heun:sde:tweedie", False, True), ("7:heun:sde:tweedie", str(max_t), True, True)]


def test_back_off_climbs_the_grid_of_its_solver_when_its_own_last_step_is_missing() -> None:
    """The v2 Push-T benchmark's grid has only Euler-last ODE triples, and E's base 1:euler:ode is not among
    them: E climbs 1, 5, 10, 25 Euler steps with the Euler last step, not straight to the 201-NFE max."""
    t = Triple.parse
    max_t = t("100:heun:sde:tweedie")
    grid = [t(f"{n}:{s}:ode:euler") for n in (1, 5, 10, 25) for s in ("euler", "heun")]
    e = t("1:euler:ode")
    steps = _backoff_steps({"E": e}, {"E": e}, max_t, {"E": 10}, grid)
    assert [str(up) for _, _, up in steps] == ["1:euler:ode:euler"]  # 2 NFE: the next rung up from 1
    out = back_off({"E": e}, {"E": e}, max_t, {"E": 10},
                   lambda m, w: {"passed": m["E"].nfe >= 26, "n_success": m["E"].nfe}, grid)[1]
    assert [s["to"] for s in out] == [f"{n}:euler:ode:euler" for n in (1, 5, 10, 25)]
    # past the grid's last Euler rung: max (no Heun rung: another solver is not a step up the same ladder)
    assert str(_backoff_steps({"E": t("25:euler:ode:euler")}, {"E": e}, max_t, {"E": 10}, grid)[0][2]) == str(max_t)


def test_back_off_does_not_pay_for_a_one_episode_lead() -> None:
    """No step of a round passes: C 25 -> 50 (cheaper by batched calls) wins back 2, E 1 -> 50 3 successes.
    With the default slack of 1 episode the cheaper step is kept; a costlier one needs a lead of 2 or more;
    slack 0 keeps the strict best, as before the option."""
    t = Triple.parse
    max_t = t("100:heun:sde:tweedie")
    grid = [t("50:euler:ode:euler")]
    chosen = {"C": t("25:euler:ode:euler"), "E": t("1:euler:ode")}
    calls = {"C": 2831, "E": 171}

    def whole(lead):
        def run(mapping, what):  # 138 + what each climb wins back; passes only with both climbs
            k = 138 + 2 * (mapping["C"].nfe > 26) + lead * (mapping["E"].nfe > 1)
            return {"success_rate": k / 150, "n_success": k, "passed": k >= 138 + 2 + lead}
        return run

    def first_round(lead, **kw):
        steps = back_off(dict(chosen), chosen, max_t, calls, whole(lead), grid, vector=50, **kw)[1]
        return [(s["label"], s["n_success"]) for s in steps if s["round"] == 1 and s["kept"]]

    assert first_round(3) == [("C", 140)]  # E's lead is one episode: noise
    assert first_round(3, slack=0) == [("E", 141)]
    assert first_round(4) == [("E", 142)]  # a lead of two episodes is paid for
    assert first_round(4, slack=2) == [("C", 140)]


def test_back_off_tries_labels_never_seen_at_max_last() -> None:
    """A label with no calls in the all-max run adds no compute by the estimate, yet trying it costs a whole
    run: it comes after every label that was seen."""
    t = Triple.parse
    max_t = t("100:heun:sde:tweedie")
    chosen = {"I": t("1:euler:ode"), "N": t("1:euler:ode"), "C": t("10:euler:ode")}
    steps = _backoff_steps(chosen, {**chosen}, max_t, {"N": 27, "C": 1451}, ())
    assert [lab for _, lab, _ in steps] == ["N", "C", "I"] and steps[-1][0] == 0


def test_back_off_counts_batched_calls_when_envs_step_together() -> None:
    """The v2 Push-T calibration's labels (calls at max, 50 envs): E on 4% of the calls climbing 1 -> 50
    Euler steps costs more than C on 89% going 25 -> 50, because one env at E adds a call to the control step;
    one env at a time (vector 1) it is the other way round, as calls x added NFE says."""
    t = Triple.parse
    max_t = t("100:heun:sde:tweedie")
    chosen = {"C": t("25:euler:ode:euler"), "E": t("1:euler:ode")}
    grid = [t("50:euler:ode:euler")]
    calls = {"C": 2831, "E": 171, "I": 161, "N": 94}
    assert [lab for _, lab, _ in _backoff_steps(chosen, chosen, max_t, calls, grid, vector=1)] == ["E", "C"]
    batched = _backoff_steps(chosen, chosen, max_t, calls, grid, vector=50)
    assert [lab for _, lab, _ in batched] == ["C", "E"]
    one = _backoff_steps(chosen, chosen, max_t, calls, grid, vector=1)
    assert dict((lab, a) for a, lab, _ in one) == {"C": 2831 * 25, "E": 171 * 50}  # calls x added NFE
    # 50 envs: about 3257 / 50 = 65 control steps; E is in 1 - (1 - 171/3257)^50 = 93% of them
    e_added = dict((lab, a) for a, lab, _ in batched)["E"]
    assert e_added == pytest.approx(3257 / 50 * (1 - (1 - 171 / 3257) ** 50) * 50, rel=1e-6)


def test_back_off_keeps_a_mapping_that_passes_and_ends_at_all_max() -> None:
    t = Triple.parse
    max_t = t("10:heun:ode")
    base = {"A": t("1:euler:ode"), "B": max_t}
    never = back_off({"A": t("1:euler:ode"), "B": t("1:euler:ode")}, base, max_t, {"A": 1, "B": 1},
                     lambda m, w: {"success_rate": 0.0, "passed": False})
    # A: base = chosen, so straight to max; round 1 tries A then B, keeps A (a tie: the first); round 2 B
    assert [(s["round"], s["label"], s["kept"]) for s in never[1]] == [(1, "A", True), (1, "B", False), (2, "B", True)]
    assert all(s["to"] == str(max_t) for s in never[1])
    kept = back_off({"A": t("1:euler:ode"), "B": max_t}, base, max_t, {"A": 1, "B": 1},
                    lambda m, w: {"success_rate": 1.0, "passed": True})
    assert kept[1] == [] and kept[0]["passed"]


class _MostlyC:
    """A classifier (the runtime's protocol) that says I on about one frame in five (by the frame's bytes,
    so the same frame always gets the same label) and C on the rest."""

    classes = CLASSES

    def predict(self, images: np.ndarray) -> np.ndarray:
        rows = np.zeros((len(images), len(CLASSES)), dtype=np.float32)
        for i, im in enumerate(images):
            rows[i, 0 if zlib.crc32(np.ascontiguousarray(im).tobytes()) % 5 == 0 else 2] = 1.0
        return rows


def test_rare_labels_skip_their_search_and_the_whole_mapping_decides(ckpt: Path) -> None:
    """min_share: a label seen on fewer than that share of the all-max calls takes the cheapest candidate
    without a run of its own; the whole-mapping check (with its back-off) still has the last word."""
    spec = ClassifierSpec("mostly-c", _MostlyC(), MAPPING)
    out = calibrate(CalibrationConfig(env="pusht", grid=GRID, seed=300000, episodes=4, vector=2, max_steps=48,
                                      tolerance=0.05, min_share=0.5, flat=False), str(ckpt), spec)
    max_t = Triple.parse(out["max_triple"])
    calls = out["baseline"]["label_calls"]
    assert out["min_share"] == 0.5 and 0 < calls.get("I", 0) < calls["C"], calls
    ev_i, ev_c = out["labels"]["I"], out["labels"]["C"]
    assert ev_i["share"] == pytest.approx(calls["I"] / sum(calls.values())) and ev_i["share"] < 0.5
    cheapest = _candidates([Triple.parse(t) for t in GRID], Triple.parse(MAPPING["I"]), max_t)[0]
    assert ev_i["skipped"] and ev_i["tried"] == [] and "min_share" in ev_i["reason"]
    assert ev_i["chosen"] == str(cheapest)
    assert ev_c["share"] > 0.5 and ev_c["tried"] and not ev_c["skipped"]  # the common label is searched as before
    assert out["labels"]["N"]["observed_calls"] == 0 and out["labels"]["N"]["chosen"] == str(Triple.parse(MAPPING["N"]))
    assert out["combined"]["passed"]
    # runs: all-max, the common label's candidates, the whole mapping, any back-off steps; none for I
    assert out["runs"] == 1 + len(ev_c["tried"]) + 1 + len(out["backoff"])


def test_min_share_is_checked() -> None:
    base = {"env": "pusht", "mapping": MAPPING, "grid": GRID[:2], "episodes": 1, "vector": 1, "seed": 400000}
    with pytest.raises(RuntimeConfigError, match="min_share: must be less than 1"):
        CalibrationConfig(**base, min_share=1.5)
    with pytest.raises(RuntimeConfigError, match="min_share: .*needs the whole-mapping check"):
        CalibrationConfig(**base, min_share=0.05, verify=False)


def test_the_margin_raises_the_floor_by_standard_errors_up_to_the_all_max_rate() -> None:
    assert floor_of(146, 150, 0.02, 0.0) == pytest.approx(146 / 150 - 0.02)  # no margin: the plain tolerance
    p = 147 / 152
    se = (2 * p * (1 - p) / 150) ** 0.5
    assert floor_of(146, 150, 0.05, 1.0) == pytest.approx(146 / 150 - 0.05 + se)
    assert floor_of(146, 150, 0.02, 1.0) == pytest.approx(146 / 150)  # capped: all-max's own rate passes
    assert floor_of(150, 150, 0.05, 1.0) > 1 - 0.05  # a perfect baseline still has an error (smoothed rate)
    assert floor_of(48, 50, 0.02, 1.0) == pytest.approx(48 / 50)  # 50 episodes: one SE exceeds 2 points
    assert floor_of(10, 10, 0.0, 3.0) == 1.0


def test_calibration_reports_the_floor_it_used(policy) -> None:
    """A random tiny policy never succeeds: the margin cannot lift the floor above all-max's 0%, and the
    evidence says which floor and how many successes of how many episodes every verdict used."""
    out = calibrate(CalibrationConfig(env="pusht", mapping=MAPPING, grid=GRID[:1], seed=500000, episodes=2, vector=2,
                                      max_steps=4, margin_se=1.0), policy)
    assert out["margin_se"] == 1.0 and out["floor"] == 0.0 and out["needed_successes"] == 0
    assert out["episodes_per_run"] == 2 and out["combined"]["passed"]


def test_calibration_runs_under_the_escalation_it_is_given(policy, tmp_path: Path) -> None:
    """The mapping is calibrated with the controller options it will run with: escalation included, in the
    evidence and in the journal's fingerprint (a journal of runs without it is not replayed)."""
    spec = ClassifierSpec("s", Scripted(["I", "N", "C", "E"], [[0, 0, 0, 1]]), MAPPING)  # E at every step
    base = {"env": "pusht", "grid": GRID[:1], "seed": 500000, "episodes": 1, "vector": 1, "max_steps": 32}
    journal = tmp_path / "j.jsonl"
    plain = calibrate(CalibrationConfig(**base), policy, spec, journal=journal)
    assert plain["options"]["escalate"] is None
    esc = calibrate(CalibrationConfig(**base, escalate="E:1"), policy, spec, journal=journal)
    assert esc["options"]["escalate"] == {"E": 1} and esc["options"]["escalate_triple"] == esc["max_triple"]
    assert esc["replayed_runs"] == 0 and (tmp_path / "j.jsonl.stale").is_file()
    with pytest.raises(RuntimeConfigError, match="escalate"):
        calibrate(CalibrationConfig(**base, escalate="G:1"), policy, spec, journal=journal)


@pytest.mark.parametrize("bad", [-0.5, 6, True, "1"])
def test_margin_is_checked(bad) -> None:
    base = {"env": "pusht", "mapping": MAPPING, "grid": GRID[:1], "episodes": 1, "vector": 1, "seed": 400000}
    with pytest.raises(RuntimeConfigError, match="margin_se: must be"):
        CalibrationConfig(**base, margin_se=bad)


def test_an_interrupted_calibration_resumes_from_its_journal(ckpt: Path, cnn_spec: ClassifierSpec,
                                                              tmp_path: Path) -> None:
    """Every finished run is in the journal; a rerun replays them (a line cut by a kill is ignored) and ends
    with the same evidence; another configuration does not replay them, and keeps the old file aside."""
    journal = tmp_path / "calib.jsonl"
    cfg = {"env": "pusht", "grid": GRID, "seed": 300000, "episodes": 2, "vector": 2, "max_steps": 16, "tolerance": 0.05,
           "flat": False}
    things = (str(ckpt), cnn_spec)
    first = calibrate(CalibrationConfig(**cfg), *things, journal=journal)
    lines = journal.read_text().splitlines()
    recorded = len(lines) - 1  # the first line is the configuration's fingerprint
    assert first["replayed_runs"] == 0 and recorded == 2 and first["runs"] >= recorded

    def same(a: dict, b: dict) -> bool:
        skip = {"created_at", "wall_s", "replayed_runs"}
        return {k: v for k, v in a.items() if k not in skip} == {k: v for k, v in b.items() if k not in skip}

    # killed after the all-max run, in the middle of writing the next (the tiny policy never succeeds, so
    # every candidate passes without a run: the all-max run and the whole-mapping check are the runs here)
    journal.write_text("\n".join(lines[:2]) + "\n" + lines[2][: len(lines[2]) // 2])
    messages: list[str] = []
    resumed = calibrate(CalibrationConfig(**cfg), *things, journal=journal, progress=lambda f, m: messages.append(m))
    assert resumed["replayed_runs"] == 1 and same(first, resumed)
    assert [m for m in messages if "replayed from the journal" in m][0].startswith("all labels at max")
    again = calibrate(CalibrationConfig(**cfg), *things, journal=journal)
    assert again["replayed_runs"] == recorded and same(first, again)
    # the grid and tolerance only choose runs: a run with the same mapping and need is reused
    other_grid = calibrate(CalibrationConfig(**{**cfg, "grid": GRID[:1]}), *things, journal=journal)
    assert other_grid["replayed_runs"] >= 1  # the all-max baseline at least
    # other seeds give other results: nothing replayed, the old journal kept as .stale
    moved = calibrate(CalibrationConfig(**{**cfg, "seed": 300100}), *things, journal=journal)
    assert moved["replayed_runs"] == 0 and (tmp_path / "calib.jsonl.stale").is_file()
    with pytest.raises(RuntimeConfigError, match="journal: cannot use"):
        calibrate(CalibrationConfig(**cfg), *things, journal=tmp_path / "calib.jsonl" / "inside-a-file")


def test_back_off_skips_labels_the_current_mapping_never_produced() -> None:
    """The oracle-label calibration of Push-T: the oracle never says E during an episode, so E's climb replays
    the same run; each round climbed E (its run ties the current mapping, the best of a failing round) and
    paid a whole run for nothing. With skip_unused, labels absent from the current run's calls get no rung."""
    t = Triple.parse
    max_t = t("100:heun:sde:tweedie")
    grid = [t(f"{n}:euler:ode:euler") for n in (1, 5, 10, 25)]
    chosen = {"N": t("1:euler:ode:euler"), "C": t("5:euler:ode:euler"), "E": t("1:euler:ode:euler")}
    calls = {"N": 400, "C": 1000, "E": 3}  # E seen at max (a handful of calls), never in the mapping's runs

    def whole(mapping, what):  # C at >= 10 steps passes; E never appears, whatever its triple
        k = 140 + 5 * (mapping["C"].nfe >= 11)
        return {"success_rate": k / 150, "n_success": k, "passed": k >= 145, "label_calls": {"N": 300, "C": 900}}

    steps = back_off(dict(chosen), chosen, max_t, calls, whole, grid, skip_unused=True)[1]
    assert "E" not in {s["label"] for s in steps}
    assert _kept(steps)[-1] == ("C", "10:euler:ode:euler")
    # without the flag (labels that depend on the mapping's costs: fallback, smoothing) E is tried
    steps = back_off(dict(chosen), chosen, max_t, calls, whole, grid)[1]
    assert "E" in {s["label"] for s in steps}


def _flat_eval(passing: dict[str, tuple[bool, float]], log: list[tuple[str, bool]]):
    """evaluate(t, full) for flat_search: `passing[str(t)]` = (passes, calls per episode)."""
    def evaluate(t: Triple, full: bool) -> dict:
        log.append((str(t), full))
        ok, calls = passing.get(str(t), (False, 30.0))
        return {"passed": ok, "n_success": 10 if ok else 2, "episodes": 10 if full or not ok else 9,
                "calls_per_episode": calls, "nfe_per_call": t.nfe, "label_calls": {}}
    return evaluate


def test_flat_mapping_wins_when_one_triple_is_as_cheap() -> None:
    from policy.runtime.calibration import flat_search

    grid = [Triple.parse(t) for t in ("1:euler:ode:none", "5:euler:ode:euler", "10:euler:ode:euler",
                                      "50:euler:ode:none")]
    combined = {"nfe_per_call": 23.3, "calls_per_episode": 20.0}  # the calibrated mapping: 466 NFE / episode
    log: list[tuple[str, bool]] = []
    flat = flat_search(grid, combined, _flat_eval({"5:euler:ode:euler": (True, 25.0),
                                                   "10:euler:ode:euler": (True, 20.0)}, log))
    assert flat["won"] and flat["triple"] == "5:euler:ode:euler"
    assert flat["cost_nfe_per_episode"] == pytest.approx(6 * 25.0)
    # cheapest first; the one that passed ran again on every episode; 50 steps (51 NFE) was never tried
    assert log == [("1:euler:ode:none", False), ("5:euler:ode:euler", False), ("5:euler:ode:euler", True)]
    assert "adds nothing" in flat["note"]


def test_flat_mapping_loses_to_a_cheaper_calibrated_mapping() -> None:
    from policy.runtime.calibration import flat_search

    grid = [Triple.parse(t) for t in ("1:euler:ode:none", "10:euler:ode:euler")]
    flat = flat_search(grid, {"nfe_per_call": 8.0, "calls_per_episode": 20.0},
                       _flat_eval({"10:euler:ode:euler": (True, 20.0)}, []))
    assert flat["triple"] == "10:euler:ode:euler" and not flat["won"]  # 220 NFE an episode against 160
    none = flat_search(grid, {"nfe_per_call": 8.0, "calls_per_episode": 20.0}, _flat_eval({}, []))
    assert none["triple"] is None and not none["won"] and len(none["tried"]) == 2


def test_calibration_tries_one_triple_for_every_label(ckpt: Path, cnn_spec: ClassifierSpec) -> None:
    """A random policy never succeeds, so every mapping is within the tolerance of all-max: the cheapest
    flat mapping is as good, costs less than the calibrated one (or the same), and is returned."""
    out = calibrate(CalibrationConfig(env="pusht", grid=GRID, seed=300000, episodes=2, vector=2, max_steps=16,
                                      tolerance=0.05), str(ckpt), cnn_spec)
    flat = out["flat"]
    cheapest = min((Triple.parse(t) for t in GRID), key=lambda t: (t.nfe, t.mode == "sde", t.last, str(t)))
    assert flat["triple"] == str(cheapest) and flat["tried"][0]["triple"] == str(cheapest)
    assert flat["full_run"]["episodes"] == 2  # the one that passed ran on every episode
    assert flat["cost_nfe_per_episode"] == pytest.approx(cheapest.nfe * flat["full_run"]["calls_per_episode"])
    assert flat["won"] == (flat["cost_nfe_per_episode"] <= flat["mapping_cost_nfe_per_episode"])
    if flat["won"]:
        assert set(out["mapping"].values()) == {str(cheapest)}
        assert all(ev["chosen"] == str(cheapest) for ev in out["labels"].values())
