"""Fixtures of the VLM tests: one tiny random Qwen2.5-VL built offline per session (frames: tests/support/vlm.py)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from classifiers.vlm.tiny import build_tiny_qwen25vl

    return build_tiny_qwen25vl(tmp_path_factory.mktemp("vlm") / "tiny-qwen25vl")


@pytest.fixture(scope="session")
def tiny_vlm(tiny_model: Path):
    from classifiers.vlm.loading import load_vlm

    return load_vlm(tiny_model)
