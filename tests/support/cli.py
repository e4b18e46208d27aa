"""The `dasip` console script called in this process, as a user would call it."""

from __future__ import annotations

import sys

import pytest

from app.core.config import reset_settings_cache


def run_main(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """Run `dasip ARGS...`; returns (exit code, stderr). Settings are read afresh before and after."""
    from app.cli import main

    monkeypatch.setattr(sys, "argv", ["dasip", *args])
    reset_settings_cache()
    try:
        with pytest.raises(SystemExit) as exit_info:
            main()
    finally:
        reset_settings_cache()
    return int(exit_info.value.code or 0), capsys.readouterr().err


def assert_one_line(err: str, *fragments: str) -> None:
    """A refused command's stderr: one `error: ...` line holding every fragment, no traceback."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
