"""`dasip rollout` and `dasip calibrate` end to end: real checkpoint folder, real CNN artifact, real Push-T."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from app.cli import commands_rollout  # noqa: F401  (registers the commands)
from app.cli.groups import CliError, root

runner = CliRunner()


def test_rollout_writes_json_and_csv(ckpt: Path, cnn_artifact: Path, tmp_path: Path) -> None:
    out = tmp_path / "run" / "result.json"
    res = runner.invoke(root, ["rollout", "--ckpt", str(ckpt), "--classifier", f"small={cnn_artifact}",
                               "--env", "pusht", "--modes", "max,min,adaptive", "--episodes", "2", "--seed", "100000",
                               "--vector", "2", "--max-steps", "16", "--json", str(out), "--smoothing", "grammar",
                               "--sample-seeds", "0,1", "--quiet"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data["order"] == ["adaptive:small", "max", "min"]
    assert data["classifiers"][0]["source"] == str(cnn_artifact) and data["classifiers"][0]["kind"] == "cnn"
    assert data["config"]["smoothing"] == "grammar" and data["seeds"]["sample_seeds"] == [0, 1]
    rows = list(csv.DictReader((tmp_path / "run" / "result.csv").open()))
    assert [r["name"] for r in rows] == data["order"]
    eps = list(csv.DictReader((tmp_path / "run" / "result.episodes.csv").open()))
    assert len(eps) == 3 * 2 * 2
    assert not [p for p in (tmp_path / "run").iterdir() if ".tmp-" in p.name]


def test_rollout_errors_are_one_line(ckpt: Path, cnn_artifact: Path, tmp_path: Path) -> None:
    base = ["rollout", "--ckpt", str(ckpt), "--json", str(tmp_path / "r.json"), "--episodes", "1"]
    for extra, match in ((["--modes", "adaptive"], "adaptive needs at least one classifier"),
                         (["--classifier", str(tmp_path / "none")], "no such artifact folder"),
                         (["--modes", "max", "--env", "lift"], "trained on 'pusht'"),
                         (["--modes", "max", "--mapping", "{bad"], "--mapping"),
                         (["--modes", "max", "--sample-seeds", "a,b"], "--sample-seeds")):
        res = runner.invoke(root, base + extra)
        assert isinstance(res.exception, CliError) and match in str(res.exception), (extra, res.exception)
        assert "\n" not in str(res.exception)
    assert not (tmp_path / "r.json").exists()


def test_rollout_options_come_from_the_model_and_a_config_file(ckpt: Path, tmp_path: Path) -> None:
    """Every RolloutConfig field is an option; --config reads settings from a file (a result JSON reruns its
    configuration; an older config's sample_seeds still reads) and the options given override it."""
    first = tmp_path / "a.json"
    base = ["rollout", "--ckpt", str(ckpt), "--quiet"]
    res = runner.invoke(root, [*base, "--modes", "min", "--episodes", "1", "--max-steps", "8", "--vector", "1",
                               "--inference-seeds", "3", "--record-phase", "--json", str(first)])
    assert res.exit_code == 0, res.output
    config = json.loads(first.read_text())["config"]
    assert config["inference_seeds"] == [3] and config["max_steps"] == 8 and config["ckpt"] == str(ckpt)
    second = tmp_path / "b.json"
    res = runner.invoke(root, [*base, "--config", str(first), "--seed", "100005", "--json", str(second)])
    assert res.exit_code == 0, res.output
    again = json.loads(second.read_text())["config"]
    assert again["seed"] == 100005 and {**again, "seed": config["seed"]} == config
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"modes": "min", "sample_seeds": [4], "episodes": 1, "max_steps": 8, "vector": 1}))
    res = runner.invoke(root, [*base, "--config", str(old), "--json", str(tmp_path / "c.json")])
    assert res.exit_code == 0 and json.loads((tmp_path / "c.json").read_text())["seeds"]["sample_seeds"] == [4]
    for extra, match in ((["--smoothing", "median"], "--smoothing: must be one of"),
                         (["--inference-seeds", "1,1"], "--inference-seeds/--sample-seeds: repeated seeds"),
                         (["--config", str(tmp_path / "none.json")], "--config"),
                         (["--modes", "fixed:3:warp:ode"], "--modes: 'fixed:3:warp:ode': unknown solver")):
        res = runner.invoke(root, [*base, "--json", str(tmp_path / "d.json"), *extra])
        assert isinstance(res.exception, CliError) and str(res.exception).startswith(match), (extra, res.exception)
    old.write_text(json.dumps({"modes": "min", "ckpt": "/elsewhere"}))  # a setting file names settings only
    res = runner.invoke(root, [*base, "--json", str(tmp_path / "d.json"), "--config", str(old)])
    assert isinstance(res.exception, CliError) and "unknown setting(s) ckpt" in str(res.exception)
    assert not (tmp_path / "d.json").exists()


def test_calibrate_writes_a_new_mapping_version(ckpt: Path, cnn_artifact: Path, tmp_path: Path) -> None:
    from classifiers.artifact import load_artifact, read_manifest
    from policy.triple import parse_mapping

    art = tmp_path / "cnn"
    shutil.copytree(cnn_artifact, art)
    before = read_manifest(art)
    evidence = tmp_path / "calib.json"
    args = ["calibrate", "--ckpt", str(ckpt), "--classifier", str(art), "--env", "pusht", "--seeds", "300000:2",
            "--tolerance", "0.05", "--grid", "1:euler:ode,2:heun:ode", "--vector", "2", "--max-steps", "12",
            "--no-verify", "--json", str(evidence), "--quiet"]
    res = runner.invoke(root, [*args, "--dry-run"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert read_manifest(art).mapping_version == before.mapping_version
    res = runner.invoke(root, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    out = json.loads(evidence.read_text())
    after = read_manifest(art)
    assert after.mapping_version == before.mapping_version + 1 and after.mapping == out["mapping"]
    parse_mapping(after.mapping)
    assert after.metrics["mapping_history"][-1]["mapping"] == before.mapping
    load_artifact(art)  # still a valid artifact
    # the summary a researcher reads: all-max, each label, every back-off step, the whole mapping
    loud = [a for a in args if a not in ("--no-verify", "--quiet")]
    res = runner.invoke(root, [*loud, "--dry-run"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    out = json.loads(evidence.read_text())
    assert "all-max success on validation seeds" in res.output and "whole new mapping: success" in res.output
    assert all(f"  {lab}: " in res.output for lab in out["labels"])
    assert out["backoff"] is not None  # verify ran; a mapping that passed at once prints no back-off line
    assert res.output.count("back-off round") == len(out["backoff"])
    for step in out["backoff"]:
        assert f"back-off round {step['round']}: {step['label']} {step['from']} -> {step['to']}" in res.output
    res = runner.invoke(root, ["calibrate", "--ckpt", str(ckpt), "--classifier", str(art), "--seeds", "100000:5"])
    assert isinstance(res.exception, CliError) and "overlap the test seeds" in str(res.exception)
    res = runner.invoke(root, ["calibrate", "--ckpt", str(ckpt), "--classifier", str(art), "--seeds", "x"])
    assert isinstance(res.exception, CliError) and "START:COUNT" in str(res.exception)
    res = runner.invoke(root, [*args, "--min-share", "0.05"])  # args has --no-verify: refused, nothing written
    assert isinstance(res.exception, CliError) and "needs the whole-mapping check" in str(res.exception)
    res = runner.invoke(root, [*args, "--margin-se", "-1"])  # the field's bounds are the option's
    assert res.exit_code == 2 and "--margin-se" in res.output
    res = runner.invoke(root, [*args, "--tolerance", "1"])  # an open bound: the model's message, by option
    assert isinstance(res.exception, CliError) and str(res.exception).startswith("--tolerance: must be less than 1")
    res = runner.invoke(root, [*args, "--backoff-slack", "-1"])
    assert res.exit_code == 2 and "--backoff-slack" in res.output
    assert read_manifest(art).mapping_version == after.mapping_version


@pytest.mark.parametrize("text,expected", [("300000:50", (300000, 50)), ("300000-300049", (300000, 50))])
def test_seed_ranges(text: str, expected: tuple[int, int]) -> None:
    assert commands_rollout._seed_range(text, "--seeds") == expected


def test_rollout_and_calibrate_in_local_shard_processes(ckpt: Path, cnn_artifact: Path, tmp_path: Path) -> None:
    """--shards 2 with folders (no queue): two local processes, pooled; the result equals the unsharded run's
    (one env at a time), and a sharded calibration writes the unsharded mapping."""
    from policy.runtime import compare_episodes

    base = ["rollout", "--ckpt", str(ckpt), "--classifier", f"small={cnn_artifact}", "--modes", "max,adaptive,random",
            "--episodes", "2", "--vector", "1", "--max-steps", "16", "--quiet"]
    paths = []
    for extra in ([], ["--shards", "2"]):
        paths.append(tmp_path / f"r{len(extra)}.json")
        res = runner.invoke(root, [*base, *extra, "--json", str(paths[-1])], catch_exceptions=False)
        assert res.exit_code == 0, res.output
    whole, sharded = (json.loads(p.read_text()) for p in paths)
    assert compare_episodes(whole, sharded)["identical"] and len(sharded["shards"]) == 2
    assert sharded["order"] == whole["order"] == ["adaptive:small", "max", "random:small"]
    cal = ["calibrate", "--ckpt", str(ckpt), "--classifier", str(cnn_artifact), "--seeds", "300000:2",
           "--vector", "1", "--max-steps", "16", "--grid", "1:euler:ode:none", "--tolerance", "0.5", "--no-flat",
           "--dry-run", "--quiet"]
    outs = []
    for extra in ([], ["--shards", "2"]):
        outs.append(tmp_path / f"c{len(extra)}.json")
        res = runner.invoke(root, [*cal, *extra, "--json", str(outs[-1])], catch_exceptions=False)
        assert res.exit_code == 0, res.output
    a, b = (json.loads(p.read_text()) for p in outs)
    assert a["mapping"] == b["mapping"] and a["baseline"]["n_success"] == b["baseline"]["n_success"]


def test_rollout_takes_horizons_in_modes_and_mapping(ckpt: Path, tmp_path: Path) -> None:
    """`fixed:T@N` modes and a --mapping with '@N' strings or {"triple", "action_steps"} objects run; the result
    stores the string form and logs N actions per call; a bad horizon is one line naming the option."""
    out = tmp_path / "h.json"
    mapping = json.dumps({k: {"triple": "1:euler:ode", "action_steps": 5} for k in "INGSCE"})
    res = runner.invoke(root, ["rollout", "--ckpt", str(ckpt), "--modes", "fixed:1:euler:ode@3,oracle", "--episodes",
                               "1", "--max-steps", "9", "--vector", "1", "--mapping", mapping, "--json", str(out),
                               "--quiet"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data["mapping"] == dict.fromkeys("INGSCE", "1:euler:ode:none@5")
    assert data["modes"]["fixed:1:euler:ode:none@3"]["episodes"][0]["log"]["actions"] == [3, 3, 3]
    assert data["modes"]["oracle"]["episodes"][0]["log"]["actions"] == [5, 5]
    assert data["summary"]["modes"]["oracle"]["calls_per_episode"] == 2
    base = ["rollout", "--ckpt", str(ckpt), "--json", str(tmp_path / "bad.json"), "--episodes", "1", "--quiet"]
    for extra, match in ((["--modes", "max", "--mapping", '{"I": "1:euler:ode@0"}'], "--mapping"),
                         (["--modes", "fixed:1:euler:ode@99"], "--modes"),
                         (["--modes", "frontier", "--frontier-action-steps", "4,x"], "--frontier-action-steps")):
        res = runner.invoke(root, base + extra)
        assert isinstance(res.exception, CliError) and match in str(res.exception), (extra, res.exception)
        assert "\n" not in str(res.exception)
    assert not (tmp_path / "bad.json").exists()
