"""`dasip policy train|eval|dagger`: train stochastic interpolant policies and evaluate them in closed loop."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from app.cli.groups import CliError, check_output_dir, check_output_file, policy
from app.cli.options import cli_message, config_options
from app.core.files import write_json_atomic
from policy.run_config import EvalConfig, EvaluationError, TrainConfig


def _set_threads(threads: int | None) -> None:
    if threads is not None:
        if threads < 1:
            raise CliError(f"--threads must be >= 1, got {threads}")
        import torch

        torch.set_num_threads(threads)


class _Bar:
    """A tqdm bar fed by progress(fraction, message) callbacks, made on the first report (so an argument
    error found by the library prints no empty bar above it)."""

    def __init__(self, desc: str) -> None:
        self.desc = desc
        self.bar: Any = None

    def __call__(self, fraction: float, message: str) -> None:
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=1000, desc=self.desc, unit="‰", dynamic_ncols=True, leave=True)
        n = int(round(fraction * 1000))
        self.bar.update(max(0, n - self.bar.n))
        self.bar.set_postfix_str(message, refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


@policy.command("train")
@config_options(TrainConfig, names={"obs_type": ("--obs",)})
def train_command(
    settings: TrainConfig,
    data: list[Path] = typer.Option(..., "--data", help="Episode store folder (repeat for several)."),
    out: Path = typer.Option(..., "--out", help="Checkpoint folder to write."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run saved in --out (its settings; "
                                "--epochs: the total to reach)."),
    init_from: Path | None = typer.Option(None, help="Start from another checkpoint's weights (new schedule)."),
    threads: int | None = typer.Option(None, min=1, help="torch threads (default: torch's)."),
) -> None:
    """Train a SIP policy on episode stores; writes config.json, model.safetensors (EMA), normalizer.json, loss.png.

    Every setting of policy.run_config.TrainConfig is an option; --config FILE.json reads them from a file
    and the options given override it."""
    from policy.configuration_sip import SIPConfigError
    from policy.dataset import DatasetError
    from policy.normalize import NormalizerError
    from policy.train import TRAIN_STATE_NAME, TrainingError, train

    _set_threads(threads)
    for d in data:
        if not d.exists():
            raise CliError(f"--data {d}: no such folder")
    check_output_dir(out, "--out")
    if out.exists() and not resume and any(out.iterdir()):
        raise CliError(f"--out {out}: exists and is not empty (use --resume to continue it)")
    if resume and not (out / TRAIN_STATE_NAME).is_file():
        typer.echo(f"note: --resume: no {TRAIN_STATE_NAME} in {out}, so this is a new run", err=True)
    bar = _Bar("train")
    try:
        result = train([str(d) for d in data], out, settings, progress=bar, resume=resume, init_from=init_from)
    except (TrainingError, DatasetError, SIPConfigError, NormalizerError) as exc:
        raise CliError(cli_message(str(exc), train_command.option_labels)) from None
    finally:
        bar.close()
    typer.echo(f"{out}: {result.steps} steps, {result.epochs} epochs, final loss {result.final_loss:.4f}, "
               f"{result.n_parameters:,} parameters, {result.elapsed_s / 60:.1f} min")


@policy.command("eval")
@config_options(EvalConfig, names={"inference_seed": ("--sample-seed",)})
def eval_command(
    settings: EvalConfig,
    ckpt: Path = typer.Option(..., "--ckpt", help="Checkpoint folder."),
    json_out: Path = typer.Option(..., "--json", help="Where to write the results."),
    video: Path | None = typer.Option(None, "--video", help="Folder for one mp4 per episode."),
    threads: int | None = typer.Option(None, min=1),
) -> None:
    """Closed-loop rollouts at one fixed triple: success, coverage, NFE and wall time per call and per episode.

    Every setting of policy.run_config.EvalConfig is an option; --config FILE.json reads them from a file."""
    from policy.evaluate import evaluate
    from policy.modeling_sip import CheckpointError, SIPPolicy

    _set_threads(threads)
    check_output_file(json_out, "--json")  # before the run, not after it
    if video is not None:
        check_output_dir(video, "--video")
    try:
        pol = SIPPolicy.from_pretrained(ckpt)
    except CheckpointError as exc:
        raise CliError(str(exc)) from None
    bar = _Bar(f"eval {settings.triple}")
    try:
        result = evaluate(pol, settings, video_dir=video, progress=bar)
    except EvaluationError as exc:
        raise CliError(cli_message(str(exc), eval_command.option_labels)) from None
    finally:
        bar.close()
    result["ckpt"] = str(ckpt)
    write_json_atomic(json_out, result, indent=2)
    cov = result["mean_max_coverage"]
    typer.echo(f"{settings.env} {settings.triple}: success {result['n_success']}/{result['episodes']} "
               f"({result['success_rate']:.0%})" + (f", mean max coverage {cov:.3f}" if cov is not None else "")
               + f", {result['per_call']['wall_ms_median']:.1f} ms per call (median) -> {json_out}")


@policy.command("dagger")
def dagger_command(
    ckpt: Path = typer.Option(..., "--ckpt", help="Checkpoint to start from."),
    data: list[Path] = typer.Option(..., "--data", help="The demonstrations it was trained on (repeatable)."),
    env: str = typer.Option(..., "--env"),
    out: Path = typer.Option(..., "--out", help="Work folder: round_N/data and round_N/ckpt."),
    rounds: int = typer.Option(2),
    episodes: int = typer.Option(50, help="Rollouts per round."),
    epochs: int = typer.Option(50, help="Training epochs per round."),
    seed: int = typer.Option(200000, help="First rollout seed (keep clear of the evaluation seeds)."),
    triple: str = typer.Option("10:euler:ode"),
    beta: float = typer.Option(0.0, help="Probability per chunk of executing the expert instead."),
    vector: int = typer.Option(16),
    lr: float = typer.Option(1e-4, help="Peak learning rate of each round's fine-tuning (cosine, 500 warm-up steps)."),
    threads: int | None = typer.Option(None),
) -> None:
    """Roll out the policy, relabel visited states with the scripted expert, append, train further."""
    from policy.dagger import DaggerError, dagger
    from policy.modeling_sip import CheckpointError
    from policy.train import TrainingError

    _set_threads(threads)
    check_output_dir(out, "--out")
    if out.exists() and any(out.iterdir()):
        raise CliError(f"--out {out}: exists and is not empty")
    bar = _Bar("dagger")
    try:
        rounds_done = dagger(ckpt, data, env, out, rounds=rounds, episodes_per_round=episodes,
                             epochs_per_round=epochs, seed=seed, triple=triple, beta=beta, vector=vector,
                             lr=lr, progress=bar)
    except (DaggerError, TrainingError, CheckpointError) as exc:
        raise CliError(str(exc)) from None
    finally:
        bar.close()
    for r in rounds_done:
        typer.echo(f"round {r.round}: {r.episodes} rollouts ({r.rollout_success:.0%} success), {r.steps} steps "
                   f"relabelled -> {r.checkpoint}")
