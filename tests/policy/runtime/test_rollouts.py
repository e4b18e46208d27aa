"""Rollout runs on real Push-T with a tiny policy and a tiny CNN artifact: every mode behaves as defined."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from policy.runtime import (
    ABLATION_GRID,
    ClassifierSpec,
    Controller,
    RolloutCancelled,
    RolloutConfig,
    RuntimeConfigError,
    episodes_csv,
    matched_triple,
    modes_csv,
    paper_tables,
    run_rollouts,
    success_table,
    time_table,
)
from policy.runtime.controller import ClassifierSource
from policy.triple import MIN_TRIPLE, Triple, parse_mapping
from tests.support.paths import ROOT
from tests.support.runtime import CLASSES, MAPPING, Scripted

MAX = Triple.parse(MAPPING["C"])


@pytest.fixture(scope="module")
def result(ckpt: Path, cnn_spec: ClassifierSpec, tmp_path_factory: pytest.TempPathFactory) -> dict:
    videos = tmp_path_factory.mktemp("videos")
    progress: list[tuple[float, str]] = []
    res = run_rollouts(RolloutConfig(env="pusht", modes="max,min,adaptive,oracle,random,matched,fixed:2:heun:ode",
                                     episodes=3, seed=100000, inference_seeds=[0, 1], vector=2, max_steps=24,
                                     video_episodes=1, video_size=64),
                       str(ckpt), [cnn_spec], video_dir=str(videos), progress=lambda f, m: progress.append((f, m)))
    res["_progress"] = progress
    return res


def _steps(result: dict, mode: str) -> list[dict]:
    rows = []
    for e in result["modes"][mode]["episodes"]:
        log = e["log"]
        rows += [dict(zip(log, vals, strict=True)) for vals in zip(*log.values(), strict=True)]
    return rows


def test_every_mode_runs_the_same_seeds(result: dict) -> None:
    assert result["order"] == ["adaptive:cnn", "oracle", "max", "min", "fixed:2:heun:ode:none", "random:cnn",
                               "matched:cnn"]
    for mode in result["modes"].values():
        pairs = [(e["sample_seed"], e["seed"]) for e in mode["episodes"]]
        assert pairs == [(s, 100000 + i) for s in (0, 1) for i in range(3)]
        for e in mode["episodes"]:
            assert 1 <= e["steps"] <= 24 and e["calls"] == len(e["log"]["nfe"]) and e["nfe"] == sum(e["log"]["nfe"])
    assert result["seeds"] == {"env": [100000, 100001, 100002], "sample_seeds": [0, 1]}
    assert result["code_version"] and result["config"]["episodes"] == 3
    fractions = [f for f, _ in result["_progress"]]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    # a phase before the first episode, then a report after every control step (not only per episode)
    assert result["_progress"][0] == (0.0, f"starting {result['vector']} pusht environments")
    calls = sum(e["calls"] for m in result["modes"].values() for e in m["episodes"])
    episodes = sum(len(m["episodes"]) for m in result["modes"].values())
    assert len(fractions) >= calls / result["vector"] and len(fractions) > episodes


def test_fixed_budget_modes(result: dict) -> None:
    for mode, triple in (("max", MAX), ("min", MIN_TRIPLE), ("fixed:2:heun:ode:none", Triple.parse("2:heun:ode"))):
        steps = _steps(result, mode)
        assert steps and all(s["triple"] == str(triple) and s["nfe"] == triple.nfe for s in steps)
        assert all(s["label"] is None for s in steps)
        assert result["modes"][mode]["triple"] == str(triple)
    assert result["max_triple"] == str(MAX)


def test_adaptive_labels_pick_the_mapped_triple(result: dict, cnn_spec: ClassifierSpec) -> None:
    mapping = parse_mapping(cnn_spec.mapping)
    steps = _steps(result, "adaptive:cnn")
    for s in steps:
        assert s["label"] in CLASSES and s["label"] == s["raw_label"]  # no fallback, no smoothing asked for
        assert s["triple"] == str(mapping[s["label"]]) and s["nfe"] == mapping[s["label"]].nfe
        assert 0 < s["confidence"] <= 1 and s["classifier_s"] > 0 and s["policy_s"] > 0
        assert s["phase"] in "INGSCE"


def test_controller_label_is_the_classifiers_argmax(policy, cnn_spec: ClassifierSpec) -> None:
    from policy.envs import make_env

    env = make_env("pusht")
    ctl = Controller(policy, source=ClassifierSource(cnn_spec.classifier, 96), mapping=parse_mapping(MAPPING))
    ep = ctl.start(env, 100003, 0)
    for _ in range(3):
        probs = cnn_spec.classifier.predict(env.render(96)[None])[0]
        (chunk,) = ctl.step([ep])
        assert ep.log["raw_label"][-1] == CLASSES[int(np.argmax(probs))]
        assert ep.log["confidence"][-1] == pytest.approx(float(probs.max()), abs=1e-4)
        for a in chunk:
            ep.push(env.step(a)[0])
    env.close()


def test_oracle_labels_are_the_phase(result: dict) -> None:
    mapping = parse_mapping(MAPPING)
    steps = _steps(result, "oracle")
    assert all(s["label"] == s["phase"] and s["triple"] == str(mapping[s["label"]]) for s in steps)
    assert result["summary"]["modes"]["oracle"]["oracle_agreement"] == 1.0


def test_random_follows_the_adaptive_histogram_and_matched_its_nfe(result: dict) -> None:
    adaptive = result["summary"]["modes"]["adaptive:cnn"]
    rnd = result["modes"]["random:cnn"]
    assert rnd["label_histogram"] == adaptive["label_histogram"]
    mapping = parse_mapping(MAPPING)
    for s in _steps(result, "random:cnn"):
        assert s["label"] in adaptive["label_histogram"] and s["triple"] == str(mapping[s["label"]])
    mean = adaptive["nfe_per_call"]
    assert result["modes"]["matched:cnn"]["reference_mean_nfe_per_call"] == pytest.approx(mean)
    pool = [t for t in [*ABLATION_GRID, *mapping.values(), MIN_TRIPLE, MAX] if t.nfe <= MAX.nfe]
    assert result["modes"]["matched:cnn"]["triple"] == str(matched_triple(mean, pool))


def test_summary_comparisons(result: dict) -> None:
    modes = result["summary"]["modes"]
    mx = modes["max"]
    for s in modes.values():
        assert s["fold_vs_max"]["nfe"] == pytest.approx(mx["nfe_total"] / s["nfe_total"])
        assert s["fold_vs_max"]["compute_s"] == pytest.approx(mx["compute_s_total"] / s["compute_s_total"])
        assert s["success_diff_vs_max"] == pytest.approx(100 * (s["success_rate"] - mx["success_rate"]))
        assert s["vs_oracle"]["nfe"] == pytest.approx(s["nfe_total"] / modes["oracle"]["nfe_total"])
        assert len(s["per_seed"]) == 2 and s["episodes"] == 6
        assert s["mean_max_coverage"] is not None
        paired = s["success_vs_max_paired"]
        if s is mx:
            assert paired is None
            continue
        # every mode ran the same 6 (inference seed, env seed) pairs as max: the paired table covers them all
        assert paired["pairs"] == 6
        assert paired["both"] + paired["only_this"] == s["n_success"]
        assert paired["both"] + paired["only_reference"] == mx["n_success"]
        assert paired["diff_points"] == pytest.approx(s["success_diff_vs_max"])
        assert paired["ci95_points"][0] <= paired["diff_points"] <= paired["ci95_points"][1]
    assert modes["min"]["nfe_per_call"] == 1 and modes["max"]["nfe_per_call"] == MAX.nfe
    assert modes["max"]["classifier_s_total"] == 0 and modes["adaptive:cnn"]["classifier_s_total"] > 0
    assert 0 < modes["adaptive:cnn"]["classifier_share"] < 1


def test_tables_csv_json_and_videos(result: dict) -> None:
    payload = {k: v for k, v in result.items() if k != "_progress"}
    again = json.loads(json.dumps(payload))
    assert again["summary"]["order"] == result["order"]
    for text in (time_table(result), success_table(result), paper_tables([result])):
        assert "Max compute" in text and "Adaptive (cnn)" in text
    assert len(modes_csv(result).strip().splitlines()) == 1 + 7
    assert len(episodes_csv(result).strip().splitlines()) == 1 + 7 * 6
    videos = [e["video"] for m in result["modes"].values() for e in m["episodes"] if e["video"]]
    assert len(videos) == 7  # first episode of the first inference seed, every mode
    import av

    with av.open(str(Path(result["video_dir"]) / videos[0])) as c:
        assert sum(1 for _ in c.decode(video=0)) >= 2


def test_plots(result: dict, tmp_path: Path) -> None:
    from policy.runtime import plot_compute_along_episode, plot_success_vs_compute, steps_along_episode

    log = steps_along_episode(result, "adaptive:cnn", 100001, 1)
    assert len(log["nfe"]) == len(log["label"]) >= 1
    for p in (plot_compute_along_episode(result, "adaptive:cnn", 100001, tmp_path / "a.png", 1),
              plot_success_vs_compute(result, tmp_path / "b.png")):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(KeyError, match="no episode"):
        steps_along_episode(result, "max", 5)


def test_same_configuration_repeats_exactly(ckpt: Path, cnn_spec: ClassifierSpec) -> None:
    cfg = {"env": "pusht", "modes": "adaptive", "episodes": 2, "vector": 2, "max_steps": 16, "inference_seeds": [5]}
    a, b = run_rollouts(cfg, str(ckpt), [cnn_spec]), run_rollouts(cfg, str(ckpt), [cnn_spec])
    for ea, eb in zip(a["modes"]["adaptive:cnn"]["episodes"], b["modes"]["adaptive:cnn"]["episodes"], strict=True):
        assert ea["log"]["triple"] == eb["log"]["triple"] and ea["max_coverage"] == eb["max_coverage"]


def test_confidence_fallback_and_mapping_override(policy) -> None:
    # I 0.45 is the top label, C 0.40 the second: below a 0.5 threshold the costlier C triple is used
    clf = Scripted(CLASSES, [[0.45, 0.05, 0.40, 0.10]])
    spec = ClassifierSpec("scripted", clf, MAPPING)
    base = {"modes": "adaptive", "episodes": 1, "vector": 1, "max_steps": 16}
    fell = run_rollouts({**base, "confidence_threshold": 0.5}, policy, [spec])["modes"]["adaptive:scripted"]["episodes"][0]["log"]
    assert set(fell["label"]) == {"C"} and set(fell["raw_label"]) == {"I"} and all(fell["fallback"])
    assert set(fell["triple"]) == {str(MAX)}
    kept = run_rollouts({**base, "confidence_threshold": 0.4}, policy, [spec])["modes"]["adaptive:scripted"]["episodes"][0]["log"]
    assert set(kept["label"]) == {"I"} and not any(kept["fallback"])
    override = {**MAPPING, "I": "3:euler:ode:none"}
    res = run_rollouts({**base, "mapping": override}, policy, [spec])
    assert set(res["modes"]["adaptive:scripted"]["episodes"][0]["log"]["triple"]) == {"3:euler:ode:none"}
    assert res["mapping"]["I"] == "3:euler:ode:none"


def test_smoothing_in_closed_loop(policy) -> None:
    # the classifier jumps I -> C -> I: with the grammar the budget goes through N, with hysteresis it holds
    clf = Scripted(CLASSES, [[1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 1, 0], [1, 0, 0, 0]])
    base = {"modes": "adaptive", "episodes": 1, "vector": 1, "max_steps": 32, "smoothing": "grammar"}
    log = run_rollouts(base, policy, [ClassifierSpec("s", clf, MAPPING)])["modes"]["adaptive:s"]["episodes"][0]["log"]
    assert log["raw_label"] == ["I", "C", "C", "I"] and log["label"] == ["I", "N", "C", "N"]


def test_escalation_after_a_label_overstays(policy) -> None:
    # I E E E E I E: with E:2 the third and later E of a run get the escalation triple; a new run starts over
    rows = [[1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 0, 1], [1, 0, 0, 0], [0, 0, 0, 1]]
    base = {"modes": "adaptive", "episodes": 1, "vector": 1, "max_steps": 56}

    def run(**options):  # type: ignore[no-untyped-def]
        spec = ClassifierSpec("s", Scripted(CLASSES, rows), MAPPING)
        return run_rollouts({**base, **options}, policy, [spec])

    plain = run()["modes"]["adaptive:s"]["episodes"][0]["log"]
    assert plain["label"] == list("IEEEEIE") and not any(plain["escalated"])
    res = run(escalate="E:2")
    log = res["modes"]["adaptive:s"]["episodes"][0]["log"]
    assert log["label"] == list("IEEEEIE")  # the label is kept, only its triple changes
    assert log["escalated"] == [False, False, False, True, True, False, False]
    assert log["triple"] == [MAPPING["I"], MAPPING["E"], MAPPING["E"], str(MAX), str(MAX), MAPPING["I"], MAPPING["E"]]
    assert log["nfe"][3] == MAX.nfe and log["nfe"][2] == 1
    assert res["summary"]["modes"]["adaptive:s"]["escalation_rate"] == pytest.approx(2 / 7)
    assert res["options"]["escalate"] == {"E": 2} and res["options"]["escalate_triple"] == str(MAX)
    own = run(escalate={"E": 3, "I": 1}, escalate_triple="7:euler:ode")["modes"]["adaptive:s"]["episodes"][0]["log"]
    assert own["escalated"] == [False, False, False, False, True, False, False]
    assert own["triple"][4] == "7:euler:ode:none"
    assert "escalation_rate" in modes_csv(res).splitlines()[0].split(",")


@pytest.mark.parametrize("escalate,match", [
    ("E", "not LABEL:STEPS"), ("E:0", ">= 1"), ("E:x", "not LABEL:STEPS"), ({"E": True}, ">= 1"),
    ("G:2", "G not in the mapping of classifier 's'"), (7, "expected LABEL:STEPS"),
])
def test_bad_escalation_is_one_clear_error(policy, escalate, match: str) -> None:
    spec = ClassifierSpec("s", Scripted(CLASSES, [[1, 0, 0, 0]]), MAPPING)
    with pytest.raises(RuntimeConfigError, match=match):
        run_rollouts({"modes": "adaptive", "episodes": 1, "escalate": escalate}, policy, [spec])


def test_cancel(policy) -> None:
    calls = []

    def stop() -> bool:
        calls.append(1)
        return len(calls) > 2

    with pytest.raises(RolloutCancelled):
        run_rollouts({"modes": "min", "episodes": 2, "vector": 1, "max_steps": 40}, policy, should_stop=stop)


def test_action_steps_changes_the_calls_not_the_callers_policy(policy) -> None:
    res = run_rollouts({"modes": "min", "episodes": 1, "vector": 1, "max_steps": 24, "action_steps": 3}, policy)
    assert res["checkpoint"]["action_steps"] == 3 and res["config"]["action_steps"] == 3
    assert res["modes"]["min"]["episodes"][0]["calls"] == 8  # 24 steps / 3
    assert policy.config.n_action_steps == 8


@pytest.mark.parametrize("change,match", [
    ({"episodes": 0}, "episodes"),
    ({"modes": "max,best"}, "unknown mode 'best'"),
    ({"modes": "adaptive"}, "adaptive needs at least one classifier"),
    ({"modes": "fixed:ten:euler:ode"}, "steps"),
    ({"inference_seeds": [1, 1]}, "inference_seeds: repeated"),
    ({"sample_seeds": [1, 1]}, "sample_seeds: repeated"),  # the older name of the setting is still read
    ({"smoothing": "median"}, "smoothing: must be one of"),
    ({"mapping": {"I": "1:euler"}}, "mapping"),
    ({"env": "lift"}, "trained on 'pusht'"),
    ({"action_steps": 16}, r"action_steps: must be an integer in 1\.\.15"),
    ({"episodes": True}, "episodes: must be an integer, got True"),  # a flag is not a count
    ({"vector": 2.0}, "vector: must be an integer"),
    ({"video_dir": "/tmp/x"}, "video_dir: is not a setting"),  # a folder is an argument, not a setting
])
def test_bad_configuration_is_one_clear_error(policy, change: dict, match: str) -> None:
    cfg = {"modes": "max", "episodes": 1, **change}
    with pytest.raises(RuntimeConfigError, match=match):
        run_rollouts(cfg, policy)


def test_a_missing_checkpoint_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(RuntimeConfigError, match="ckpt: .*no such checkpoint"):
        run_rollouts({"modes": "max", "episodes": 1}, str(tmp_path / "nonexistent"))


def test_the_configuration_is_stored_with_the_result(policy) -> None:
    """The stored config: the settings under their current names, plus what the run was given (checkpoint
    folder, classifier names, video folder) under the keys results have always used."""
    res = run_rollouts({"modes": "min", "episodes": 1, "vector": 1, "max_steps": 8, "sample_seeds": [3]}, policy)
    config = res["config"]
    assert config["inference_seeds"] == [3] and "sample_seeds" not in config
    assert (config["ckpt"], config["classifiers"], config["video_dir"]) == (None, [], None)
    assert RolloutConfig.parse({k: v for k, v in config.items() if k in RolloutConfig.model_fields}) == \
        RolloutConfig(modes="min", episodes=1, vector=1, max_steps=8, inference_seeds=[3])


def test_classifier_of_another_task_is_refused(policy, cnn_spec: ClassifierSpec) -> None:
    """An artifact that learned from Lift frames on a Push-T run: refused before any episode, by name."""
    lift = dataclasses.replace(cnn_spec, name="liftcnn", env="lift")
    with pytest.raises(RuntimeConfigError, match=r"classifiers\[0\]: artifact .* learned from 'lift' frames.*'pusht'"):
        run_rollouts({"modes": "max,adaptive", "episodes": 1}, policy, [lift])
    # the same task, or a task not recorded (older artifacts), runs
    for env in ("pusht", ""):
        ok = dataclasses.replace(cnn_spec, env=env)
        res = run_rollouts({"modes": "adaptive", "episodes": 1, "max_steps": 8}, policy, [ok])
        assert res["classifiers"][0]["env"] == env


def test_lift_oracle_mode_runs() -> None:
    """The same runtime on robosuite Lift: oracle phases from its privileged state, no coverage."""
    import torch

    from policy.envs import make_env
    from policy.modeling_sip import SIPConfig, SIPPolicy
    from policy.normalize import MinMax, Normalizer
    from tests.support.policy import TINY

    env = make_env("lift")
    state_dim, action_dim = env.state_dim, env.action_dim
    env.close()
    torch.manual_seed(0)
    cfg = SIPConfig(task="lift", state_dim=state_dim, action_dim=action_dim, **TINY)
    pol = SIPPolicy(cfg, Normalizer({"state": MinMax(-np.ones(state_dim), np.ones(state_dim)),
                                     "action": MinMax(-np.ones(action_dim), np.ones(action_dim))})).eval()
    res = run_rollouts({"env": "lift", "modes": "oracle,min", "episodes": 1, "vector": 1,
                        "max_steps": 16, "mapping": {k: MAPPING.get(k, "5:euler:ode") for k in "INGSCE"}}, pol)
    oracle = res["modes"]["oracle"]["episodes"][0]
    assert oracle["max_coverage"] is None and oracle["steps"] == 16
    assert all(lab == ph for lab, ph in zip(oracle["log"]["label"], oracle["log"]["phase"], strict=True))


def test_run_episodes_stops_when_decided(policy) -> None:
    from policy.envs import make_env
    from policy.runtime import run_episodes

    envs = [make_env("pusht", max_steps=8) for _ in range(2)]
    ctl = Controller(policy, fixed=MIN_TRIPLE)
    seen: list[int] = []
    recs = run_episodes(ctl, envs, [10, 11, 12, 13, 14], 0, on_episode=lambda r: seen.append(r["seed"]),
                        decided=lambda records: len(records) >= 3)
    assert len(recs) == 3 and [r["seed"] for r in recs] == sorted(seen) and set(seen) < {10, 11, 12, 13, 14}
    full = run_episodes(ctl, envs, [10, 11, 12], 0)
    assert [r["seed"] for r in full] == [10, 11, 12] and all(r["steps"] == 8 for r in full)
    for env in envs:
        env.close()


def test_image_policy_reuses_the_observation_frame(cnn_spec: ClassifierSpec) -> None:
    """An image-observation policy: the env renders obs images, and the classifier reads the same frame when
    it asks for that size (no second render)."""
    from tests.support.policy import tiny_policy

    pol = tiny_policy(obs_type="image")
    res = run_rollouts({"modes": "adaptive,min", "episodes": 1, "vector": 1, "max_steps": 16, "frame_size": 24},
                       pol, [cnn_spec])
    ep = res["modes"]["adaptive:cnn"]["episodes"][0]
    assert ep["steps"] == 16 and ep["calls"] == 2
    assert res["checkpoint"]["obs_type"] == "image"
    from policy.envs import make_env

    env = make_env("pusht", image_size=24)
    obs = env.reset(0)
    src = ClassifierSource(cnn_spec.classifier, 24)
    assert src.frame(env, obs) is obs["image"]
    assert ClassifierSource(cnn_spec.classifier, 32).frame(env, obs).shape == (32, 32, 3)
    env.close()


def test_pooling_runs_on_disjoint_seeds_gives_the_summary_of_one_run(result: dict) -> None:
    # bench/pool_results.py joins runs of one configuration on disjoint env seeds (to settle small differences)
    import copy
    import sys

    sys.path.insert(0, str(ROOT / "bench"))
    from pool_results import pool

    seeds = sorted(result["seeds"]["env"])
    halves = []
    for part in (seeds[:1], seeds[1:]):
        r = copy.deepcopy({k: v for k, v in result.items() if k != "_progress"})
        for m in r["modes"].values():
            m["episodes"] = [e for e in m["episodes"] if e["seed"] in part]
        r["seeds"]["env"] = part
        halves.append(r)
    pooled, notes = pool(halves, ["a", "b"])
    assert notes == [] and pooled["order"] == result["order"]
    for name, s in result["summary"]["modes"].items():
        p = pooled["summary"]["modes"][name]
        assert (p["episodes"], p["n_success"], p["nfe_total"]) == (s["episodes"], s["n_success"], s["nfe_total"])
        assert p.get("success_vs_max_paired") == s.get("success_vs_max_paired")
    with pytest.raises(SystemExit):  # the same episodes twice are not a bigger sample
        pool([halves[0], halves[0]], ["a", "a"])
