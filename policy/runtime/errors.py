"""Errors of the adaptive runtime: one line that names the field or file and the problem."""

from __future__ import annotations


class RuntimeConfigError(ValueError):
    """A rollout or calibration configuration that cannot run (names the field and the problem)."""


class RolloutCancelled(Exception):
    """`should_stop()` answered True between two control steps; nothing was returned."""
