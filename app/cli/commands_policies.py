"""`dasip policy import|list`: register a checkpoint folder in the data dir's policy registry (app.jobs.policies),
so rollout and calibrate jobs can name it by id."""

from __future__ import annotations

from pathlib import Path

import typer

from app.cli.groups import CliError, policy


@policy.command("import")
def import_command(
    path: Path = typer.Argument(..., help="A checkpoint folder (config.json, model.safetensors, normalizer.json)."),
    name: str | None = typer.Option(None, "--name", help="Name shown in the studio (default: the folder's name)."),
) -> None:
    """Copy a policy checkpoint into the data dir's policies/ (checked by loading it); prints its id."""
    from app.core.config import get_settings
    from app.jobs.policies import import_policy
    from app.services.errors import ServiceError

    try:
        policy_id = import_policy(get_settings(), path, name)
    except ServiceError as exc:
        raise CliError(exc.message) from None
    typer.echo(policy_id)


@policy.command("list")
def list_command() -> None:
    """The registered checkpoints (and the repo's checkpoints/), one per line: id, task, obs, name."""
    from app.core.config import get_settings
    from app.core.db import get_database, migrate
    from app.jobs.policies import list_policies

    settings = get_settings()
    migrate(settings)
    for p in list_policies(get_database(settings), settings):
        cfg = p["config"] or {}
        typer.echo(f"{p['id']}\t{cfg.get('task')}\t{cfg.get('obs_type')}\t{p['name']}")
