"""Entry point of the `dasip` console script."""

from __future__ import annotations

import importlib
import sys

from app.cli.groups import CliError, root

# Each module attaches its commands to the groups in app.cli.groups when imported.
COMMAND_MODULES = (
    "commands_demo",
    "commands_labels",
    "commands_users",
    "commands_serve",
    "commands_policy",
    "commands_policies",
    "commands_rollout",
    "commands_jobs",
)
for _name in COMMAND_MODULES:
    importlib.import_module(f"app.cli.{_name}")


def main() -> None:
    try:
        root()
    except CliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)


__all__ = ["main", "root", "CliError"]
