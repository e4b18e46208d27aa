"""The `dasip` command tree. Command modules attach their commands to these groups."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import typer

from app.core.config import get_settings
from app.core.db import Database, DatabaseError, get_database, migrate
from app.services.errors import ServiceError

root = typer.Typer(
    name="dasip",
    help="DASIP studio: label robot frames, train difficulty classifiers, run adaptive SIP rollouts.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

demo = typer.Typer(help="Scripted-expert demonstrations.", no_args_is_help=True)
user = typer.Typer(help="Accounts.", no_args_is_help=True)
token = typer.Typer(help="Personal API tokens.", no_args_is_help=True)
export = typer.Typer(help="Export labels, models and datasets.", no_args_is_help=True)
train = typer.Typer(help="Train difficulty classifiers (enqueued as jobs unless --inline).", no_args_is_help=True)
policy = typer.Typer(help="Stochastic interpolant policies: train and evaluate.", no_args_is_help=True)
artifact = typer.Typer(help="The classifier artifact registry.", no_args_is_help=True)
suggestions = typer.Typer(help="Machine suggestions: a project's suggester (an artifact, or the policy's difficulty "
                          "labels) and its label for each frame, never a vote.", no_args_is_help=True)

root.add_typer(demo, name="demo")
root.add_typer(user, name="user")
root.add_typer(token, name="token")
root.add_typer(export, name="export")
root.add_typer(train, name="train")
root.add_typer(policy, name="policy")
root.add_typer(artifact, name="artifact")
root.add_typer(suggestions, name="suggestions")



class CliError(Exception):
    """A problem the user can fix: printed as one line, exit status 2, no traceback."""


@contextlib.contextmanager
def service_errors() -> Iterator[None]:
    """A service's refusal in the block (ServiceError: an unknown name, a conflict, bad input) as a CliError."""
    try:
        yield
    except ServiceError as exc:
        raise CliError(exc.message) from None


def open_db() -> Database:
    """The configured database, migrated first (a command may be the first thing run on a new data dir)."""
    settings = get_settings()
    try:
        migrate(settings)
    except DatabaseError as exc:
        raise CliError(str(exc)) from None
    return get_database(settings)


@contextlib.contextmanager
def database() -> Iterator[Database]:
    """``open_db()`` for a block whose ServiceErrors leave as CliErrors::

        with database() as db:
            user_service.create_user(db, name, role, password)
    """
    db = open_db()
    with service_errors():
        yield db


def _first_existing_parent(path: Path) -> Path:
    parent = path.absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    return parent


def check_output_file(path: Path, option: str) -> None:
    """Fail before a long run when its result file could not be written (a folder there, or a file on the way)."""
    if path.is_dir():
        raise CliError(f"{option} {path}: is a folder (give a file name)")
    parent = _first_existing_parent(path)
    if not parent.is_dir():
        raise CliError(f"{option} {path}: {parent} is a file, not a folder")


def check_output_dir(path: Path, option: str) -> None:
    """Fail before a long run when its output folder could not be made (a file there, or on the way)."""
    if path.exists() and not path.is_dir():
        raise CliError(f"{option} {path}: is a file, not a folder")
    parent = _first_existing_parent(path)
    if not parent.is_dir():
        raise CliError(f"{option} {path}: {parent} is a file, not a folder")
