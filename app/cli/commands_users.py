"""`dasip user add|list|passwd` and `dasip token create|list|revoke`."""

from __future__ import annotations

import getpass
import sys

import typer

from app.cli.groups import CliError, database, token, user
from app.core.security import generate_password
from app.services import users as user_service


def _read_password(from_stdin: bool) -> tuple[str, bool]:
    """(password, generated?)"""
    if from_stdin:
        line = sys.stdin.readline().rstrip("\r\n")
        if not line:
            raise CliError("--password-stdin: no password on standard input")
        return line, False
    if sys.stdin.isatty():
        first = getpass.getpass("password: ")
        if first != getpass.getpass("again: "):
            raise CliError("the two passwords differ")
        return first, False
    return generate_password(), True


@user.command("add")
def user_add(
    name: str = typer.Argument(..., help="user name (letters, digits, _ . -)"),
    role: str = typer.Option("annotator", "--role", help="admin, researcher or annotator"),
    password_stdin: bool = typer.Option(False, "--password-stdin", help="read the password from standard input"),
) -> None:
    """Create an account. Without --password-stdin: asks on a terminal, else generates one and prints it once."""
    with database() as db:
        password, generated = _read_password(password_stdin)
        created = user_service.create_user(db, name, role, password)
    typer.echo(f"created {created.role} {created.name}")
    if generated:
        typer.echo(f"password: {password}")


@user.command("list")
def user_list() -> None:
    """All accounts: name, role, active, simulated."""
    with database() as db:
        rows = user_service.list_users(db)
    typer.echo(f"{'name':<24} {'role':<11} {'active':<7} simulated")
    for u in rows:
        typer.echo(f"{u.name:<24} {u.role:<11} {'yes' if u.is_active else 'no':<7} {'yes' if u.is_simulated else 'no'}")


@user.command("passwd")
def user_passwd(
    name: str,
    password_stdin: bool = typer.Option(False, "--password-stdin", help="read the password from standard input"),
    revoke_tokens: bool = typer.Option(False, "--revoke-tokens",
                                       help="also revoke the user's API tokens (without it they keep working)"),
) -> None:
    """Set a user's password: all of the user's sessions end; API tokens only with --revoke-tokens."""
    with database() as db:
        password, generated = _read_password(password_stdin)
        with db.read() as session:
            target = user_service.get_user_by_name(session, name)
        before = user_service.token_counts(db, target.id)
        user_service.update_user(db, target.id, password=password, revoke_tokens=revoke_tokens)
    typer.echo(f"password of {name} changed; their sessions ended")
    if revoke_tokens:
        typer.echo(f"{before} API token(s) revoked")
    elif before:
        typer.echo(f"{before} API token(s) still work: add --revoke-tokens to revoke them")
    if generated:
        typer.echo(f"password: {password}")


@token.command("create")
def token_create(
    name: str = typer.Argument(..., help="the user the token acts as"),
    label: str = typer.Option("cli", "--label", help="a name for the token, to tell tokens apart"),
) -> None:
    """A personal API token for NAME, printed once: send it as `Authorization: Bearer <token>`."""
    with database() as db:
        with db.read() as session:
            target = user_service.get_user_by_name(session, name)
        raw, _row = user_service.create_token(db, target.id, label)
    typer.echo(raw)


@token.command("list")
def token_list(name: str = typer.Argument(None, help="only this user's tokens")) -> None:
    with database() as db:
        owner = None
        if name:
            with db.read() as session:
                owner = user_service.get_user_by_name(session, name).id
        rows = user_service.list_tokens(db, owner)
    for t in rows:
        state = "revoked" if t.revoked_at else "active"
        typer.echo(f"{t.id:>5} {t.prefix}... user={t.user_id} {t.name} {state}")


@token.command("revoke")
def token_revoke(token_id: int) -> None:
    with database() as db:
        user_service.revoke_token(db, token_id)
    typer.echo(f"token {token_id} revoked")
