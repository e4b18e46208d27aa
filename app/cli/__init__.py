"""Entry point of the `dasip` console script."""

from __future__ import annotations

import sys

from app.cli.groups import CliError, root

# Each module attaches its commands to the groups in app.cli.groups.
from app.cli import commands_demo  # noqa: E402,F401  (imported for its commands)
from app.cli import commands_policy  # noqa: E402,F401
from app.cli import commands_rollout  # noqa: E402,F401


def main() -> None:
    try:
        root()
    except CliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)


__all__ = ["main", "root", "CliError"]
