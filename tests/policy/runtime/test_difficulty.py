"""The difficulty signal: recorded states restored in real Push-T, both triples played with shared noise,
labels written, read back and turned into classifier training frames; bad input refused in one line."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.cli import commands_difficulty  # noqa: F401  (registers the commands)
from app.cli.groups import CliError, root
from policy.runtime.difficulty import (
    CSV_FIELDS,
    DifficultyConfig,
    DifficultyError,
    labelled_frames,
    measure_difficulty,
    read_labels,
    relabel,
    write_labels,
)

FAST = {"every": 4, "horizon": 6, "inference_seeds": [0, 1], "batch": 8}


@pytest.fixture(scope="module")
def store(policy, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from policy.runtime.recording import record_rollouts

    out = tmp_path_factory.mktemp("difficulty") / "tiny-rollouts"
    record_rollouts(policy, "pusht", out, episodes=2, seed=400000, triple="2:euler:ode", vector=2, frame_size=32,
                    max_steps=24)
    return out


@pytest.fixture(scope="module")
def doc(policy, store: Path) -> dict:
    return measure_difficulty({**FAST, "cheap": "1:euler:ode", "costly": "4:euler:ode:euler"}, policy, store)


def test_recorded_store_has_what_a_replay_needs(store: Path) -> None:
    from policy.episodes import EpisodeStore

    s = EpisodeStore.open(store)
    assert s.n_episodes == 2 and [e.seed for e in s.episodes] == [400000, 400001]
    assert {"img", "state", "action", "reward", "sim_state", "phase"} <= set(s.keys)
    assert s.array("img").shape[1:] == (32, 32, 3)
    assert all(e.length == 24 for e in s.episodes)  # the tiny random policy never succeeds: 24 steps each


def test_restoring_a_sim_state_reproduces_the_recorded_observation_and_its_future(store: Path) -> None:
    from policy.envs import make_env
    from policy.episodes import EpisodeStore

    s = EpisodeStore.open(store)
    data = s.episode(1)
    env = make_env("pusht")
    env.reset(123)  # somewhere else first: the restore must not depend on the env's past
    for t in (0, 5, 17):
        obs = env.restore(data["sim_state"][t])
        np.testing.assert_allclose(obs["state"], data["state"][t], atol=1e-3)
        assert np.array_equal(env.render(32), data["img"][t])
        for k in range(t, t + 4):  # the recorded actions from there lead to the recorded next states
            obs, _, _, _ = env.step(data["action"][k])
            np.testing.assert_allclose(obs["state"], data["state"][k + 1], atol=1e-2)
    env.close()


def test_identical_triples_diverge_nowhere(policy, store: Path) -> None:
    """Shared noise: the same SDE triple twice draws the same Gaussians, so actions agree exactly and outcomes
    to float rounding (pymunk numbers the shapes of each fresh space anew, which can reorder contacts)."""
    doc = measure_difficulty({**FAST, "cheap": "3:euler:sde:tweedie", "costly": "3:euler:sde:tweedie"}, policy, store)
    rows = doc["rows"]
    assert len(rows) == 2 * 6 and doc["measure"]["restore_max_error"] < 1e-3
    assert all(r["divergence_px"] == 0.0 and abs(r["gain"]) < 1e-9 for r in rows)
    assert all(r["label"] == "L" and r["soft_H"] == 0.0 for r in rows)


def test_different_triples_diverge_and_seeds_differ(policy, store: Path) -> None:
    doc = measure_difficulty({**FAST, "cheap": "1:euler:ode", "costly": "5:heun:sde:tweedie"}, policy, store)
    rows = doc["rows"]
    assert all(r["divergence_px"] > 0 for r in rows)
    assert any(len(set(r["gains"])) > 1 for r in rows)  # two inference seeds, two outcomes somewhere
    assert {r["split"] for r in rows} <= {"train", "val", "test"}
    assert rows[0]["episode_name"] == "tiny-rollouts/ep0000" and rows[0]["env_seed"] == 400000
    again = measure_difficulty({**FAST, "cheap": "1:euler:ode", "costly": "5:heun:sde:tweedie", "batch": 5},
                               policy, store)
    # batching changes nothing beyond float rounding of a batched network
    np.testing.assert_allclose([r["gains"] for r in again["rows"]], [r["gains"] for r in rows], atol=1e-6)


def test_labels_from_threshold_and_share() -> None:
    rows = [{"gain": g, "gains": [g, g], "divergence_px": 1.0, "oracle_phase": "C", "cheap_success": 0.0,
             "costly_success": 0.0} for g in (0.0, 0.01, 0.05, 0.3)]
    doc = relabel({"rows": rows}, threshold=0.02)
    assert [r["label"] for r in rows] == ["L", "L", "H", "H"]
    assert [r["phase_budget"] for r in rows] == ["C-", "C-", "C+", "C+"]
    assert doc["summary"]["by_phase"]["C"]["share_H"] == 0.5
    relabel(doc, share=0.25)
    assert [r["label"] for r in rows] == ["L", "L", "L", "H"] and doc["rule"]["share"] == 0.25
    with pytest.raises(DifficultyError, match="share"):
        relabel(doc, share=1.5)


def test_labels_file_round_trips(doc: dict, tmp_path: Path) -> None:
    paths = write_labels(doc, tmp_path / "labels")
    assert [p.name for p in paths] == ["labels.json", "labels.csv"]
    back = read_labels(paths[0])
    assert back == json.loads(json.dumps(doc))
    rows = read_labels(paths[1])["rows"]
    assert [(r["episode"], r["step"], r["label"]) for r in rows] == [(r["episode"], r["step"], r["label"])
                                                                     for r in doc["rows"]]
    for got, want in zip(rows, doc["rows"], strict=True):
        assert got["gain"] == pytest.approx(want["gain"], rel=1e-5, abs=1e-9)
        assert got["episode_name"] == want["episode_name"] and got["source"] == "machine:difficulty"
    with open(paths[1], newline="") as f:
        assert tuple(csv.DictReader(f).fieldnames or ()) == CSV_FIELDS
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


def test_labels_become_classifier_training_frames(doc: dict, store: Path) -> None:
    from classifiers.data import LabelledFrames
    from classifiers.training.inputs import check_inputs

    for target, size in (("budget", 32), ("phase", 48)):  # 32: the stored frames; 48: rendered from sim_state
        fields = labelled_frames(doc, store, target=target, frame_size=size)
        assert fields["images"].shape == (len(doc["rows"]), size, size, 3)
        mapping = {c: "1:euler:ode" for c in fields["classes"]}
        if len(fields["classes"]) > 1:
            checked = check_inputs(LabelledFrames(**fields, mapping=mapping), "cnn", True)
            assert len(checked.soft) == len(doc["rows"])
    budget = labelled_frames(doc, store, target="budget", frame_size=32)
    assert budget["classes"] == ["L", "H"]
    np.testing.assert_allclose(budget["targets"][:, 1], [r["soft_H"] for r in doc["rows"]])


def test_bad_input_is_refused_clearly(policy, store: Path, tmp_path: Path) -> None:
    from policy.episodes import EpisodeWriter

    bare = tmp_path / "no-sim"
    with EpisodeWriter(bare, attrs={"env": "pusht"}) as w:
        w.add_episode({"state": np.zeros((3, 18), np.float32), "action": np.zeros((3, 2), np.float32)})
    with pytest.raises(DifficultyError, match="no sim_state"):
        measure_difficulty(FAST, policy, bare)
    with pytest.raises(DifficultyError, match="cheap: "):
        DifficultyConfig(cheap="3:nope:ode")
    with pytest.raises(DifficultyError, match="episodes: "):
        measure_difficulty({**FAST, "episodes": [7]}, policy, store)
    with pytest.raises(DifficultyError, match="does not exist"):
        measure_difficulty(FAST, policy, tmp_path / "nowhere")
    from policy.runtime import RuntimeConfigError
    from policy.runtime.recording import record_rollouts

    with pytest.raises(RuntimeConfigError, match="triple: "):
        record_rollouts(policy, "pusht", tmp_path / "new", triple="2:nope:ode")
    with pytest.raises(RuntimeConfigError, match="already exists"):
        record_rollouts(policy, "pusht", store)
    (tmp_path / "x.json").write_text('{"format": "other"}')
    with pytest.raises(DifficultyError, match="not a dasip-difficulty file"):
        read_labels(tmp_path / "x.json")
    (tmp_path / "x.csv").write_text("episode,step\n1,2\n")
    with pytest.raises(DifficultyError, match="missing column"):
        read_labels(tmp_path / "x.csv")


runner = CliRunner()


def test_cli_records_and_labels(ckpt: Path, tmp_path: Path) -> None:
    data = tmp_path / "rec"
    res = runner.invoke(root, ["difficulty", "record", "--ckpt", str(ckpt), "--out", str(data), "--episodes", "1",
                               "--frame-size", "32"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    out = tmp_path / "lab" / "labels"
    res = runner.invoke(root, ["difficulty", "label", "--ckpt", str(ckpt), "--store", str(data), "--out", str(out),
                               "--cheap", "1:euler:ode", "--costly", "2:euler:ode", "--every", "50", "--horizon",
                               "4", "--sample-seeds", "0"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "| all |" in res.output and (tmp_path / "lab" / "labels.csv").is_file()
    assert read_labels(tmp_path / "lab" / "labels.json")["config"]["every"] == 50
    for extra, match in ((["--costly", "3:bogus:ode"], "--costly: "), (["--episodes", "4"], "not in the store"),
                         (["--store", str(tmp_path / "none")], "does not exist")):
        args = ["difficulty", "label", "--ckpt", str(ckpt), "--store", str(data), "--out", str(out), *extra]
        res = runner.invoke(root, args)
        assert isinstance(res.exception, CliError) and match in str(res.exception), (extra, res.exception)
        assert "\n" not in str(res.exception)
