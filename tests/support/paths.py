"""Where the repository and the tests' screenshot folder are."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
OUTPUT_DIR = ROOT / "test-output"  # screenshots (git-ignored)
