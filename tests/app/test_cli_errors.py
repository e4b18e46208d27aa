"""The `dasip` console script answers bad input with one `error: ...` line and exit 2, never a traceback."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from app.core.config import reset_settings_cache
from tests.support.cli import assert_one_line, run_main


@pytest.fixture
def data_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("DASIP_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.delenv("DASIP_DATABASE_URL", raising=False)
    monkeypatch.delenv("DASIP_PORT", raising=False)
    return tmp_path


@pytest.mark.parametrize(("args", "fragment"), [
    (["nosuchcommand"], "No such command"),
    (["user", "add"], "Missing argument"),
    (["user", "list", "--bogus"], "--bogus"),
    (["token", "revoke", "abc"], "token_id"),
    (["demo", "record", "--env", "pusht", "--episodes", "abc", "--out", "x"], "--episodes"),
    (["policy", "eval", "--ckpt", "x", "--env", "pusht"], "--json"),
])
def test_usage_errors_are_one_line(args: list[str], fragment: str, data_env: Path, monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    code, err = run_main(monkeypatch, capsys, *args)
    assert code == 2
    assert_one_line(err, fragment, "--help")


def test_help_still_exits_zero(data_env: Path, monkeypatch: pytest.MonkeyPatch,
                               capsys: pytest.CaptureFixture[str]) -> None:
    code, _ = run_main(monkeypatch, capsys, "user", "--help")
    assert code == 0


def test_bad_port_setting(data_env: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("DASIP_PORT", "abc")
    code, err = run_main(monkeypatch, capsys, "user", "list")
    assert code == 2
    assert_one_line(err, "DASIP_PORT", "'abc'")


def test_serve_port_out_of_range_and_taken(data_env: Path, monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    code, err = run_main(monkeypatch, capsys, "serve", "--port", "99999", "--no-worker")
    assert code == 2
    assert_one_line(err, "99999")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        code, err = run_main(monkeypatch, capsys, "serve", "--host", "127.0.0.1", "--port", str(port), "--no-worker")
    assert code == 2
    assert_one_line(err, f"127.0.0.1:{port}")
    assert not (data_env / "data" / "dasip.db").exists()  # refused before migrating or making the demo


def test_train_mapping_file_not_json(data_env: Path, monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    bad = data_env / "mapping.json"
    bad.write_text("{not json")
    code, err = run_main(monkeypatch, capsys, "train", "cnn", "--project", "p", "--mapping", str(bad))
    assert code == 2
    assert_one_line(err, "--mapping", "not valid JSON")


@pytest.mark.parametrize(("args", "fragments"), [
    (["cnn", "-p", "epochs=0"], ("params.epochs: must be at least 1, got 0",)),
    (["cnn", "-p", "augmnt=false"], ("params: unknown parameter(s) augmnt for train-cnn", "augment")),
    (["cnn", "--params", '{"train": {"rotation": 500}}'], ("params.rotation: must be at most 180, got 500",)),
    (["lora", "-p", "quantization=4bit"], ("params.quantization: must be one of 'none', '8bit' or 'nf4', got '4bit'",)),
])
def test_train_bad_parameter_is_one_line(args: list[str], fragments: tuple[str, ...], data_env: Path,
                                         monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = run_main(monkeypatch, capsys, "train", *args, "--project", "p")
    assert code == 2
    assert_one_line(err, *fragments)


def _dasip(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    # a child process: these commands import torch and the simulators, kept out of the app tests' process
    return subprocess.run([sys.executable, "-c", "from app.cli import main; main()", *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


def test_output_paths_checked_before_the_run(data_env: Path) -> None:
    blocker = data_env / "afile"
    blocker.write_text("x")
    res = _dasip("policy", "eval", "--ckpt", "nope", "--env", "pusht", "--json", "afile/out.json", cwd=data_env)
    assert res.returncode == 2
    assert_one_line(res.stderr, "--json", "is a file")
    res = _dasip("rollout", "--ckpt", "nope", "--json", "out.json", "--video", "afile", cwd=data_env)
    assert res.returncode == 2
    assert_one_line(res.stderr, "--video", "is a file")
    res = _dasip("policy", "train", "--data", str(data_env), "--out", "afile", cwd=data_env)
    assert res.returncode == 2
    assert_one_line(res.stderr, "--out", "is a file")


@pytest.mark.parametrize("args", [
    ["export", "labels", "--project", "p", "--out", "afile/labels.jsonl"],
    ["export", "labels", "--project", "p", "--format", "imagefolder", "--out", "afile"],
    ["export", "model", "art-0", "--out", "afile/model.zip"],
])
def test_export_paths_blocked_by_a_file(args: list[str], data_env: Path, monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    (data_env / "afile").write_text("x")
    monkeypatch.chdir(data_env)
    code, err = run_main(monkeypatch, capsys, *args)
    assert code == 2
    assert_one_line(err, "--out", "is a file")


@pytest.mark.parametrize(("env", "args", "fragment"), [
    ({"DASIP_DATABASE_URL": "garbage"}, ["user", "list"], "DASIP_DATABASE_URL"),
    ({"DASIP_JOB_STALE_S": "abc"}, ["serve", "--no-worker"], "DASIP_JOB_STALE_S"),
    ({"DASIP_JOB_STALE_S": "abc"}, ["worker"], "DASIP_JOB_STALE_S"),
])
def test_bad_settings_are_one_line(env: dict[str, str], args: list[str], fragment: str, data_env: Path,
                                   monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    code, err = run_main(monkeypatch, capsys, *args)
    assert code == 2
    assert_one_line(err, fragment)


@pytest.mark.parametrize("args", [["user", "list"], ["serve", "--no-worker"]])
def test_data_dir_that_is_a_file(args: list[str], data_env: Path, monkeypatch: pytest.MonkeyPatch,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    blocker = data_env / "not-a-dir"
    blocker.write_text("x")
    monkeypatch.setenv("DASIP_DATA_DIR", str(blocker))
    code, err = run_main(monkeypatch, capsys, *args)
    assert code == 2
    assert_one_line(err, "DASIP_DATA_DIR", "is a file")


def test_reimport_says_the_episodes_were_added_again(data_env: Path, toy_store: Path, monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli import main

    def dasip_import() -> str:
        monkeypatch.setattr(sys, "argv", ["dasip", "import", str(toy_store), "--project", "twice"])
        reset_settings_cache()
        try:
            main()
        except SystemExit as exc:  # main() exits 0 on success
            assert not exc.code, capsys.readouterr().err
        finally:
            reset_settings_cache()
        return capsys.readouterr().err

    first = dasip_import()
    assert "note:" not in first and "frames to the database" in first  # its stages, on stderr
    assert "added again" in dasip_import()
