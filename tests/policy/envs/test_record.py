"""`dasip demo record`: a dataset the episode store, the importers and the frame extractor read back."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from policy.envs import make_env, oracle, unpack_privileged
from policy.episodes import EpisodeStore
from policy.record import RecordError, record


def dasip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", "from app.cli import main; main()", *args],
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.fixture(scope="module")
def pusht_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "pusht"
    res = dasip(
        "demo",
        "record",
        "--env",
        "pusht",
        "--episodes",
        "2",
        "--out",
        str(out),
        "--seed",
        "7",
        "--image-size",
        "32",
    )
    assert res.returncode == 0, res.stderr
    assert "2 episodes" in res.stdout and "2/2 successful" in res.stdout
    assert "record pusht" in res.stderr  # the tqdm progress bar
    return out


def test_recorded_store_layout(pusht_dataset: Path) -> None:
    store = EpisodeStore.open(pusht_dataset)
    assert store.n_episodes == 2
    assert set(store.keys) == {"img", "state", "action", "reward", "success", "phase", "sim_state"}
    assert store.attrs["env"] == "pusht" and store.attrs["fps"] == 10 and store.attrs["image_size"] == 32
    assert store.attrs["phase_letters"] == "INGSCE"
    assert [e.seed for e in store.episodes] == [7, 8]
    assert all(e.success and e.expert == "scripted-pusht" for e in store.episodes)
    assert store.frame(1, 0).shape == (32, 32, 3)
    data = store.load()
    n = store.n_steps
    assert data["state"].shape == (n, 18) and data["state"].dtype == np.float32
    assert data["action"].shape == (n, 2) and data["reward"].shape == (n,)
    assert data["phase"].dtype == np.uint8 and data["phase"].max() < 6
    for i in range(2):
        sl = store.episode_slice(i)
        info = store.episodes[i]
        # ends with at least oracle.MIN_SEGMENT success steps, success never before success_step
        succ = data["success"][sl]
        assert succ[-oracle.MIN_SEGMENT :].all()
        assert not succ[: info.extra["success_step"]].any()
        assert info.length == info.extra["success_step"] + oracle.MIN_SEGMENT + 1
        # the first frame is the reset state of seed 7 + i
        env = make_env("pusht")
        np.testing.assert_array_equal(data["state"][sl][0], env.reset(7 + i)["state"])
        np.testing.assert_array_equal(store.frame(i, 0), env.render(32))
        # state and sim_state describe the same step
        p = unpack_privileged("pusht", data["sim_state"][sl][5])
        np.testing.assert_allclose(data["state"][sl][5][16:], p["agent_pos"], atol=1e-4)


def test_recorded_dataset_imports_and_extracts(pusht_dataset: Path, tmp_path: Path) -> None:
    from policy.episodes.extract import extract_frames
    from policy.episodes.importers import import_to_store

    imported = import_to_store(pusht_dataset, tmp_path / "imported")
    src = EpisodeStore.open(pusht_dataset)
    assert imported.n_steps == src.n_steps and imported.n_episodes == 2
    np.testing.assert_array_equal(imported.array("img")[:], src.array("img")[:])
    np.testing.assert_array_equal(imported.array("phase")[:], src.array("phase")[:])
    picks = extract_frames(src, every=5)
    assert picks == extract_frames(src, every=5)
    assert {p.episode for p in picks} == {0, 1}
    assert len(picks) >= src.n_steps // 5


def test_record_lift_one_episode(tmp_path: Path) -> None:
    summary = record("lift", 1, tmp_path / "lift", seed=3, image_size=24, progress=False)
    store = EpisodeStore.open(Path(summary))
    assert summary.successes == 1 and store.attrs["gripper"] == {"key": "action", "dim": 6}
    letters = "".join(oracle.PHASE_LETTERS[i] for i in store.array("phase")[:])
    assert [s[0] for s in oracle.segments(letters)][-2:] == ["G", "E"]
    assert store.frame(0, 0).shape == (24, 24, 3) and store.array("state").shape[1] == 19


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "cartpole", "--episodes", "1"], "--env: unknown task 'cartpole'"),
        (["--env", "pusht", "--episodes", "0"], "--episodes must be at least 1"),
        (["--env", "pusht", "--episodes", "1", "--image-size", "4"], "--image-size must be from 8 to 1024"),
        (["--env", "pusht", "--episodes", "1", "--seed", "-3"], "--seed must be non-negative"),
    ],
)
def test_cli_bad_arguments(tmp_path: Path, args: list[str], message: str) -> None:
    out = tmp_path / "never"
    res = dasip("demo", "record", *args, "--out", str(out))
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and lines[0].startswith(f"error: {message}"), res.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_cli_refuses_an_existing_out(tmp_path: Path) -> None:
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    res = dasip("demo", "record", "--env", "pusht", "--episodes", "1", "--out", str(out))
    assert (
        res.returncode == 2 and "already exists" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    )
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_record_errors_name_the_argument(tmp_path: Path) -> None:
    with pytest.raises(RecordError, match="episodes must be an integer"):
        record("pusht", 0, tmp_path / "a")
    with pytest.raises(RecordError, match="unknown env"):
        record("cartpole", 1, tmp_path / "b")
    assert list(tmp_path.iterdir()) == []
