"""Entry point of the `dasip` console script."""

from __future__ import annotations

import importlib
import sys

import typer

from app.cli.groups import CliError, root
from app.core.config import SettingsError

# Each module attaches its commands to the groups in app.cli.groups when imported.
COMMAND_MODULES = (
    "commands_demo",
    "commands_labels",
    "commands_users",
    "commands_serve",
    "commands_policy",
    "commands_policies",
    "commands_rollout",
    "commands_difficulty",
    "commands_jobs",
    "commands_suggestions",
)
for _name in COMMAND_MODULES:
    importlib.import_module(f"app.cli.{_name}")

# The click exceptions module typer uses (typer >= 0.2x vendors click as typer._click; older ones use click).
click_exc = sys.modules[typer.BadParameter.__module__]


def _fail(message: str, code: int = 2) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(code)


def main() -> None:
    # standalone_mode=False lets click's own usage errors reach us, so they too come out as one line
    try:
        code = root(standalone_mode=False)
    except click_exc.NoArgsIsHelpError as exc:  # a bare group: its help is what the user wants
        typer.echo(exc.ctx.get_help() if exc.ctx else str(exc), err=True)
        sys.exit(2)
    except click_exc.UsageError as exc:
        where = exc.ctx.command_path if exc.ctx else "dasip"
        _fail(f"{exc.format_message()} (see '{where} --help')", exc.exit_code)
    except click_exc.ClickException as exc:
        _fail(exc.format_message(), exc.exit_code)
    except typer.Abort:
        _fail("aborted", 1)
    except (CliError, SettingsError) as exc:
        _fail(str(exc))
    except OSError as exc:  # a path the user gave that cannot be read or written
        where = f"{exc.filename}: " if exc.filename else ""
        _fail(f"{where}{exc.strerror or exc}")
    sys.exit(code if isinstance(code, int) else 0)


__all__ = ["main", "root", "CliError"]
