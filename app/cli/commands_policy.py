"""`dasip policy train|eval|dagger`: train stochastic interpolant policies and evaluate them in closed loop."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from app.cli.groups import ACTION_STEPS_HELP, CliError, check_output_dir, check_output_file, policy
from app.core.files import write_json_atomic
from policy.vocab import INTERPOLANTS, OBS_TYPES, TARGETS, TASKS


def _set_threads(threads: int | None) -> None:
    if threads is not None:
        if threads < 1:
            raise CliError(f"--threads must be >= 1, got {threads}")
        import torch

        torch.set_num_threads(threads)


def _choice(value: str, choices: tuple[str, ...], option: str) -> str:
    v = value.strip().lower()
    if v not in choices:
        raise CliError(f"{option} {value!r}: choose from {', '.join(choices)}")
    return v


def _int_list(text: str | None, option: str) -> list[int] | None:
    if text is None:
        return None
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise CliError(f"{option} {text!r}: expected comma-separated integers, e.g. 64,128,256") from None
    if not values:
        raise CliError(f"{option}: needs at least one integer")
    return values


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
def train_command(
    data: list[Path] = typer.Option(..., "--data", help="Episode store folder (repeat for several)."),
    out: Path = typer.Option(..., "--out", help="Checkpoint folder to write."),
    interpolant: str = typer.Option("linear", help=" | ".join(INTERPOLANTS)),
    target: str = typer.Option("velocity", help=" | ".join(TARGETS)),
    epochs: int = typer.Option(100, help="Epochs (with --resume: the total to reach)."),
    obs: str = typer.Option("state", help=" | ".join(OBS_TYPES)),
    resume: bool = typer.Option(False, "--resume", help="Continue the run saved in --out."),
    init_from: Path | None = typer.Option(None, help="Start from another checkpoint's weights (new schedule)."),
    batch_size: int = typer.Option(256),
    lr: float = typer.Option(1e-4, help="AdamW learning rate."),
    checkpoint_every: int = typer.Option(50, help="Save a resumable checkpoint every N epochs."),
    seed: int = typer.Option(0),
    down_dims: str | None = typer.Option(None, help="U-Net widths, e.g. 64,128,256."),
    kernel_size: int | None = typer.Option(None),
    image_size: int | None = typer.Option(None, help="Image side of the dataset (--obs image)."),
    crop_size: int | None = typer.Option(None, help="Random-crop side (--obs image)."),
    threads: int | None = typer.Option(None, help="torch threads (default: torch's)."),
) -> None:
    """Train a SIP policy on episode stores; writes config.json, model.safetensors (EMA), normalizer.json, loss.png."""
    from policy.configuration_sip import SIPConfigError
    from policy.dataset import DatasetError
    from policy.normalize import NormalizerError
    from policy.train import TRAIN_STATE_NAME, TrainConfig, TrainingError, train

    _set_threads(threads)
    overrides: dict[str, Any] = {}
    dims = _int_list(down_dims, "--down-dims")
    if dims:
        overrides["down_dims"] = dims
    for name, value in (("kernel_size", kernel_size), ("image_size", image_size), ("crop_size", crop_size)):
        if value is not None:
            overrides[name] = value
    for d in data:
        if not d.exists():
            raise CliError(f"--data {d}: no such folder")
    check_output_dir(out, "--out")
    if out.exists() and not resume and any(out.iterdir()):
        raise CliError(f"--out {out}: exists and is not empty (use --resume to continue it)")
    if resume and not (out / TRAIN_STATE_NAME).is_file():
        typer.echo(f"note: --resume: no {TRAIN_STATE_NAME} in {out}, so this is a new run", err=True)
    cfg = TrainConfig(interpolant=_choice(interpolant, INTERPOLANTS, "--interpolant"),
                      target=_choice(target, TARGETS, "--target"), obs_type=_choice(obs, OBS_TYPES, "--obs"),
                      epochs=epochs, batch_size=batch_size, lr=lr, checkpoint_every=checkpoint_every, seed=seed,
                      policy=overrides)
    bar = _Bar("train")
    try:
        result = train([str(d) for d in data], out, cfg, progress=bar, resume=resume, init_from=init_from)
    except (TrainingError, DatasetError, SIPConfigError, NormalizerError) as exc:
        raise CliError(str(exc)) from None
    finally:
        bar.close()
    typer.echo(f"{out}: {result.steps} steps, {result.epochs} epochs, final loss {result.final_loss:.4f}, "
               f"{result.n_parameters:,} parameters, {result.elapsed_s / 60:.1f} min")


@policy.command("eval")
def eval_command(
    ckpt: Path = typer.Option(..., "--ckpt", help="Checkpoint folder."),
    env: str = typer.Option(..., "--env", help=" | ".join(TASKS)),
    episodes: int = typer.Option(50),
    seed: int = typer.Option(100000, help="First env seed (episode i uses seed + i)."),
    triple: str = typer.Option("10:heun:ode:euler", help="steps:solver:ode|sde[:none|euler|tweedie]; Heun/RK4 "
                               "on a learned velocity want the :euler last step (docs/sip.md)."),
    vector: int = typer.Option(8, help="Environments stepped together (one batched policy call)."),
    json_out: Path = typer.Option(..., "--json", help="Where to write the results."),
    video: Path | None = typer.Option(None, "--video", help="Folder for one mp4 per episode."),
    sample_seed: int = typer.Option(0, help="Seed of the sampler's noise."),
    max_steps: int | None = typer.Option(None, help="Episode step limit (default: the task's)."),
    action_steps: int | None = typer.Option(None, help=ACTION_STEPS_HELP),
    threads: int | None = typer.Option(None),
) -> None:
    """Closed-loop rollouts at one fixed triple: success, coverage, NFE and wall time per call and per episode."""
    from policy.evaluate import EvaluationError, evaluate
    from policy.modeling_sip import CheckpointError, SIPPolicy
    from policy.triple import Triple, TripleError

    _set_threads(threads)
    try:
        t = Triple.parse(triple)
    except TripleError as exc:
        raise CliError(f"--triple: {exc}") from None
    if env not in TASKS:
        raise CliError(f"--env {env!r}: choose from {', '.join(TASKS)}")
    check_output_file(json_out, "--json")  # before the run, not after it
    if video is not None:
        check_output_dir(video, "--video")
    try:
        pol = SIPPolicy.from_pretrained(ckpt)
    except CheckpointError as exc:
        raise CliError(str(exc)) from None
    bar = _Bar(f"eval {t}")
    try:
        result = evaluate(pol, env, episodes=episodes, seed=seed, triple=t, vector=vector, sample_seed=sample_seed,
                          video_dir=video, max_steps=max_steps, progress=bar, action_steps=action_steps)
    except EvaluationError as exc:
        raise CliError(str(exc)) from None
    finally:
        bar.close()
    result["ckpt"] = str(ckpt)
    write_json_atomic(json_out, result, indent=2)
    cov = result["mean_max_coverage"]
    typer.echo(f"{env} {t}: success {result['n_success']}/{result['episodes']} ({result['success_rate']:.0%})"
               + (f", mean max coverage {cov:.3f}" if cov is not None else "")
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
