"""`dasip import`, `dasip export labels`, `dasip simulate-annotators`."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from app.cli.groups import CliError, check_output_dir, check_output_file, database, export, root
from app.core.config import get_settings
from app.services import exports as export_service
from app.services import imports as import_service
from app.services.simulate import CONFUSIONS, simulate_annotators


@root.command("import")
def import_cmd(
    paths: list[Path] = typer.Argument(..., help="datasets: LeRobot v3.0, DP zarr, robomimic HDF5, videos, image folders"),
    project: str = typer.Option(..., "--project", help="project name (created with the default labels if missing)"),
    every: int = typer.Option(5, "--every", help="label every n-th step"),
    adaptive: bool = typer.Option(True, "--adaptive/--no-adaptive", help="also pick steps where something changes"),
) -> None:
    """Import episodes and extract the frames to label."""
    settings = get_settings()
    for path in paths:
        if not path.exists():
            raise CliError(f"{path}: does not exist")
    with database() as db:
        for path in paths:
            result = import_service.import_path(
                db, settings, project, path, every=every, adaptive=adaptive, create=True,
                progress=lambda _f, m: typer.echo(f"  {m}", err=True),  # stages and every 10% of the frames
            )
            typer.echo(
                f"{path}: {result.source_format}, {result.episodes} episodes, {result.frames} frames "
                f"({result.new_images} new images) -> project {result.project}"
            )
            if result.frames and not result.new_images:
                # every import adds episodes, even of a source imported before: say so, the labelling work doubles
                typer.echo(f"note: every image of {path} was already stored (imported before, into this or "
                           "another project?); its episodes were added again", err=True)


@export.command("labels")
def export_labels(
    project: str = typer.Option(..., "--project"),
    format: str = typer.Option("jsonl", "--format", help="jsonl, csv, parquet or imagefolder"),
    out: Path = typer.Option(..., "--out", help="output file (imagefolder: a new folder, or a .zip)"),
) -> None:
    """Export the project's consensus labels (a snapshot: its id and hash are in every row)."""
    if format == "imagefolder" and out.suffix != ".zip":
        check_output_dir(out, "--out")
    else:
        check_output_file(out, "--out")
    with database() as db:
        result = export_service.export_labels(db, get_settings(), project, format, out)
    typer.echo(
        f"{result.rows} frames -> {result.path} (snapshot {result.snapshot.id}, sha256 {result.snapshot.content_hash})"
    )
    typer.echo(export_service.describe_left_out(result.left_out))


@root.command("simulate-annotators")
def simulate_cmd(
    project: str = typer.Option(..., "--project"),
    users: int = typer.Option(8, "--users", help="how many simulated annotators (sim-01, sim-02, ...)"),
    accuracy: float = typer.Option(0.85, "--accuracy", help="mean share of votes equal to the oracle phase"),
    confusion: str = typer.Option("neighbour", "--confusion", help=f"one of {', '.join(CONFUSIONS)}"),
    seed: int = typer.Option(0, "--seed"),
    max_votes: int = typer.Option(None, "--max-votes", help="stop after this many votes"),
) -> None:
    """Cast votes as simulated annotators from the frames' oracle phases (marked simulated everywhere)."""
    with database() as db:
        result = simulate_annotators(
            db, project, users=users, accuracy=accuracy, confusion=confusion, seed=seed, max_votes=max_votes
        )
    typer.echo(json.dumps(result))
