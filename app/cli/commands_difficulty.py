"""`dasip difficulty record` (a policy's own episodes, with simulator state) and `dasip difficulty label`
(per-frame budget labels from replaying those states with the cheap and the costly triple; with --project, the
labels then become that project's suggester, as `dasip suggestions import-difficulty` makes them).

Thin: policy.runtime.difficulty and policy.runtime.recording do the work (docs/runtime.md, "The difficulty
signal"); policy.runtime is imported inside the commands (it loads torch).
"""

from __future__ import annotations

from pathlib import Path

import typer

from app.cli.commands_suggestions import DISPLAY_HELP, import_difficulty_file, parse_map
from app.cli.groups import CliError, check_output_dir, check_output_file, database, root
from app.cli.options import cli_message, config_options
from app.services import difficulty_suggestions as difficulty_service
from policy.runtime.difficulty import DifficultyConfig

difficulty = typer.Typer(help="A difficulty signal from the policy itself: per-frame budget labels.",
                         no_args_is_help=True)
root.add_typer(difficulty, name="difficulty")


def _policy(ckpt: Path):  # type: ignore[no-untyped-def]
    from policy.runtime import RuntimeConfigError
    from policy.runtime.rollout import load_policy

    try:
        return load_policy(str(ckpt))
    except RuntimeConfigError as exc:
        raise CliError(f"--{exc}") from None


@difficulty.command("record")
def record_command(
    ckpt: Path = typer.Option(..., "--ckpt", help="Policy checkpoint folder."),
    out: Path = typer.Option(..., "--out", help="New episode store folder."),
    env: str = typer.Option("pusht", "--env", help="Task (the checkpoint's)."),
    episodes: int = typer.Option(20, "--episodes", min=1, help="Episodes (env seeds --seed ..)."),
    seed: int = typer.Option(400000, "--seed", min=0, help="First env seed."),
    triple: str = typer.Option("5:euler:ode:euler", "--triple", help="The triple the policy runs at."),
    sample_seed: int = typer.Option(0, "--sample-seed", min=0, help="Inference seed of the sampler's noise."),
    vector: int = typer.Option(20, "--vector", min=1, help="Episodes side by side (one batched call)."),
    frame_size: int = typer.Option(96, "--frame-size", min=8, max=1024, help="Size of the stored frames."),
    threads: int = typer.Option(1, "--threads", min=1, help="Torch threads."),
) -> None:
    """Roll the policy out at one triple and store every step's frame, observation and simulator state."""
    import torch

    from policy.runtime import RuntimeConfigError
    from policy.runtime.recording import record_rollouts

    check_output_dir(out, "--out")
    if out.exists():
        raise CliError(f"--out {out}: already exists (choose a new folder)")
    torch.set_num_threads(threads)
    policy = _policy(ckpt)
    try:
        done = record_rollouts(policy, env, out, episodes=episodes, seed=seed, triple=triple,
                               inference_seed=sample_seed, vector=vector, frame_size=frame_size)
    except RuntimeConfigError as exc:
        raise CliError(f"--{exc}") from None
    typer.echo(f"{done['episodes']} episodes ({done['successes']} successful, {done['steps']} steps) -> {out}")


@difficulty.command("label")
@config_options(DifficultyConfig, names={"inference_seeds": ("--sample-seeds",)})
def label_command(
    settings: DifficultyConfig,
    ckpt: Path = typer.Option(..., "--ckpt", help="Policy checkpoint folder."),
    store: Path = typer.Option(..., "--store", help="Episode store with sim_state (dasip difficulty record)."),
    out: Path = typer.Option(..., "--out", help="Labels file: OUT.json and OUT.csv are written."),
    project: str = typer.Option(None, "--project", help="Then import the labels as this project's suggester "
                                "(its episodes: `dasip import` of the same store)."),
    map_text: str = typer.Option(None, "--map", help="With --project: file key -> project letter (keys: L, H, or "
                                 "a phase_budget such as C+); default L=L,H=H"),
    display: str = typer.Option(None, "--display", help=f"With --project: when annotators see it: {DISPLAY_HELP}"),
    quiet: bool = typer.Option(False, "--quiet", help="No progress and no table."),
) -> None:
    """Replay every --every-th recorded state with the cheap and the costly triple (shared noise) and label
    each frame H (the costly triple gains more than --threshold reward within --horizon steps) or L."""
    from policy.runtime import RuntimeConfigError
    from policy.runtime.difficulty import measure_difficulty, write_labels

    check_output_file(out, "--out")
    mapping = parse_map(map_text)
    if project is None and (mapping is not None or display is not None):
        raise CliError("--map and --display say how to import the labels: give --project too")
    if project is not None:  # refused now, not after minutes of replays
        with database() as db:
            difficulty_service.check_import(db, project, mapping, display)
    tell = None if quiet else (lambda fraction, message: typer.echo(f"  {100 * fraction:5.1f}%  {message}", err=True))
    try:
        doc = measure_difficulty(settings, str(ckpt), str(store), progress=tell)
    except RuntimeConfigError as exc:  # DifficultyError is one; a bad checkpoint is the other
        raise CliError(cli_message(str(exc), label_command.option_labels)) from None
    paths = write_labels(doc, out)
    if not quiet:
        typer.echo(summary_table(doc))
    typer.echo("wrote " + ", ".join(str(p) for p in paths))
    if project is not None:
        import_difficulty_file(paths[0], project, mapping, display)


def summary_table(doc: dict) -> str:  # type: ignore[type-arg]
    """Per oracle phase: frames, share labelled H, mean gain, divergence and both success shares."""
    lines = ["| phase | frames | H | mean gain | divergence (px) | cheap success | costly success |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    summ = doc["summary"]
    for name, s in [*summ["by_phase"].items(), ("all", summ["all"])]:
        if s["frames"]:
            lines.append(f"| {name} | {s['frames']} | {100 * s['share_H']:.0f}% | {s['mean_gain']:+.3f} | "
                         f"{s['mean_divergence_px']:.1f} | {100 * s['cheap_success']:.0f}% | "
                         f"{100 * s['costly_success']:.0f}% |")
    return "\n".join(lines)
