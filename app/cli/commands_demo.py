"""`dasip demo ...`: record scripted-expert episodes into the episode store."""

from __future__ import annotations

from pathlib import Path

import typer

from app.cli.groups import CliError, demo


@demo.command("record")
def record_command(
    env: str = typer.Option(..., "--env", help="Task: pusht, lift or can."),
    episodes: int = typer.Option(..., "--episodes", help="Number of episodes to record."),
    out: Path = typer.Option(..., "--out", help="New dataset folder (must not exist)."),
    seed: int = typer.Option(0, "--seed", help="Episode i uses seed SEED + i."),
    image_size: int = typer.Option(256, "--image-size", help="Side of the stored square frames, in pixels."),
    no_images: bool = typer.Option(False, "--no-images", help="Store no frames (low-dim data only)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Run the scripted expert and write a dataset (zarr, Diffusion Policy's replay-buffer layout)."""
    from policy.envs import TASKS
    from policy.record import RecordError, record

    if env not in TASKS:
        raise CliError(f"--env: unknown task {env!r} (choose from {', '.join(TASKS)})")
    if episodes < 1:
        raise CliError(f"--episodes must be at least 1, got {episodes}")
    if seed < 0:
        raise CliError(f"--seed must be non-negative, got {seed}")
    if not no_images and not 8 <= image_size <= 1024:
        raise CliError(f"--image-size must be from 8 to 1024, got {image_size}")
    if out.exists():
        raise CliError(f"--out {out}: already exists (choose a new folder)")
    try:
        summary = record(
            env, episodes, out, seed=seed, image_size=None if no_images else image_size, progress=not quiet
        )
    except RecordError as exc:
        raise CliError(str(exc)) from None
    typer.echo(
        f"wrote {summary.out}: {summary.episodes} episodes, {summary.steps} steps, "
        f"{summary.successes}/{summary.episodes} successful, {summary.steps_per_second:.0f} steps/s"
    )
