"""`dasip policy import|list`: register a checkpoint folder in the data dir's policy registry
(app.services.policies), so rollout and calibrate jobs can name it by id."""

from __future__ import annotations

from pathlib import Path

import typer

from app.cli.groups import database, policy, service_errors
from app.core.config import get_settings
from app.services.policies import import_policy, list_policies


@policy.command("import")
def import_command(
    path: Path = typer.Argument(..., help="A checkpoint folder (config.json, model.safetensors, normalizer.json)."),
    name: str | None = typer.Option(None, "--name", help="Name shown in the studio (default: the folder's name)."),
) -> None:
    """Copy a policy checkpoint into the data dir's policies/ (checked by loading it); prints its id."""
    with service_errors():
        policy_id = import_policy(get_settings(), path, name)
    typer.echo(policy_id)


@policy.command("list")
def list_command() -> None:
    """The registered checkpoints (and the repo's checkpoints/), one per line: id, task, obs, name."""
    with database() as db:
        rows = list_policies(db, get_settings())
    for p in rows:
        cfg = p["config"] or {}
        typer.echo(f"{p['id']}\t{cfg.get('task')}\t{cfg.get('obs_type')}\t{p['name']}")
