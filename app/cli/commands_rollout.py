"""`dasip rollout` (compare modes in closed loop) and `dasip calibrate` (a new mapping version for an artifact).

The app side of policy/runtime: classifier artifacts are loaded here with `classifiers.load_artifact` and
handed to the runtime with their manifest's mapping (policy never imports classifiers). policy.runtime is
imported inside the commands: it loads torch, which `dasip --help` and the other commands do not need.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import typer

from app.cli.groups import ACTION_STEPS_HELP, CliError, check_output_dir, check_output_file, root
from app.core.files import write_text_atomic


def _parse_classifier(text: str) -> tuple[str | None, Path]:
    # NAME=PATH names the classifier in the results; a bare PATH is named after its folder
    name, sep, path = text.partition("=")
    if sep and name and os.sep not in name:
        return name, Path(path)
    return None, Path(text)


def classifier_specs(items: list[str]) -> list[Any]:
    """Load artifacts ('PATH' or 'NAME=PATH') into ClassifierSpecs with their manifest mappings."""
    from classifiers.artifact import ArtifactError, load_artifact, read_manifest
    from policy.runtime import ClassifierSpec

    specs: list[ClassifierSpec] = []
    used: set[str] = set()
    for item in items:
        name, path = _parse_classifier(item)
        try:
            manifest = read_manifest(path)
            clf = load_artifact(path)
        except ArtifactError as exc:
            raise CliError(f"--classifier {item}: {exc}") from None
        base = name or path.resolve().name
        name, i = base, 2
        while name in used:
            name, i = f"{base}-{i}", i + 1
        used.add(name)
        specs.append(ClassifierSpec(name, clf, dict(manifest.mapping), source=str(path), kind=manifest.kind,
                                    env=manifest.env,
                                    info={"mapping_version": manifest.mapping_version,
                                          "snapshot": manifest.snapshot}))
    return specs


def _mapping_option(text: str | None) -> dict[str, str] | None:
    """--mapping: a preset name (paper, paper-3level), a JSON file, or inline JSON."""
    if text is None:
        return None
    from policy.triple import MAPPING_PRESETS

    if text in MAPPING_PRESETS:
        return dict(MAPPING_PRESETS[text])
    path = Path(text)
    raw = path.read_text() if path.is_file() else text
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as exc:
        where = str(path) if path.is_file() else "--mapping"
        raise CliError(f"{where}: not a preset ({', '.join(MAPPING_PRESETS)}), a JSON file or JSON ({exc.msg})"
                       ) from None
    if isinstance(data, dict) and isinstance(data.get("mapping"), dict):
        data = data["mapping"]  # a calibration result file
    if not isinstance(data, dict):
        raise CliError("--mapping: expected an object of label -> triple")
    return {str(k): v for k, v in data.items()}


def _ints(text: str, option: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise CliError(f"{option} {text!r}: expected comma-separated integers") from None
    if not values:
        raise CliError(f"{option}: give at least one integer")
    return values


def _seed_range(text: str, option: str) -> tuple[int, int]:
    """'START:COUNT' or 'FIRST-LAST' -> (start, count)."""
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            start, count = int(a), int(b)
        elif "-" in text.strip("-"):
            a, b = text.split("-", 1)
            start, count = int(a), int(b) - int(a) + 1
        else:
            raise ValueError
    except ValueError:
        raise CliError(f"{option} {text!r}: expected START:COUNT (300000:50) or FIRST-LAST (300000-300049)") from None
    if start < 0 or count < 1:
        raise CliError(f"{option} {text!r}: needs a start >= 0 and at least one seed")
    return start, count


class _Bar:
    """A tqdm bar made on the first report (a configuration error then prints no empty bar)."""

    def __init__(self, desc: str, quiet: bool) -> None:
        self.bar: Any = None
        self.desc, self.quiet = desc, quiet

    def __call__(self, fraction: float, message: str) -> None:
        if self.bar is None and not self.quiet:
            from tqdm import tqdm

            self.bar = tqdm(total=1000, desc=self.desc, unit="‰", dynamic_ncols=True, leave=True)
        if self.bar is not None:
            self.bar.update(max(0, int(round(fraction * 1000)) - self.bar.n))
            self.bar.set_postfix_str(message[-60:], refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _threads(threads: int | None) -> None:
    if threads is not None:
        if threads < 1:
            raise CliError(f"--threads must be >= 1, got {threads}")
        import torch

        torch.set_num_threads(threads)


@root.command("rollout")
def rollout_command(
    ckpt: Path = typer.Option(..., "--ckpt", help="Policy checkpoint folder."),
    classifier: list[str] = typer.Option([], "--classifier", help="Artifact folder, or NAME=FOLDER (repeat)."),
    env: str = typer.Option("pusht", "--env", help="pusht | lift | can"),
    modes: str = typer.Option("max,min,adaptive,oracle,random,matched", "--modes",
                              help="Comma-separated: max, min, adaptive, oracle, random, matched, fixed:TRIPLE."),
    episodes: int = typer.Option(50, "--episodes"),
    seed: int = typer.Option(100000, "--seed", help="Env seed of the first episode (Push-T test states)."),
    sample_seeds: str = typer.Option("0", "--sample-seeds", help="Inference seeds, e.g. 0,1,2 (spread)."),
    vector: int = typer.Option(8, "--vector", help="Environments run side by side (grouped policy calls)."),
    json_out: Path = typer.Option(..., "--json", help="Result JSON (CSV files are written beside it)."),
    video: Path | None = typer.Option(None, "--video", help="Folder for episode videos with label and triple."),
    video_episodes: int | None = typer.Option(None, help="Videos per mode (first inference seed); default all."),
    mapping: str | None = typer.Option(None, help="Override mapping: preset (paper), JSON file or inline JSON."),
    max_triple: str | None = typer.Option(None, help="Triple of the max mode (default: the mapping's costliest)."),
    confidence: float | None = typer.Option(None, help="Below this confidence use the costlier of the top two."),
    smoothing: str = typer.Option("none", help="none | grammar | hysteresis | grammar+hysteresis"),
    hold: int = typer.Option(2, help="Hysteresis: control steps a new label must persist."),
    hold_up: int | None = typer.Option(None, help="Hysteresis for a costlier label (default: --hold)."),
    escalate: str | None = typer.Option(None, help="Adaptive: LABEL:N[,...]: a label kept more than N control "
                                                   "steps in a row gets --escalate-triple (e.g. E:3)."),
    escalate_triple: str | None = typer.Option(None, help="Triple of an escalated step (default: the max triple)."),
    frame_size: int = typer.Option(96, help="Size the classifier's frame is rendered at."),
    no_batch: bool = typer.Option(False, "--no-batch", help="One policy call per environment (no grouping)."),
    max_steps: int | None = typer.Option(None, help="Override the task's step limit."),
    action_steps: int | None = typer.Option(None, help=ACTION_STEPS_HELP),
    threads: int | None = typer.Option(None, help="torch threads."),
    device: str = typer.Option("cpu", help="cpu | cuda | auto"),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar and no tables."),
) -> None:
    """Roll out a policy in every mode on the same seeds; write JSON + CSV and print the paper's two tables."""
    from policy.runtime import (
        RolloutConfig,
        RuntimeConfigError,
        frontier_table,
        run_rollouts,
        success_table,
        time_table,
        write_result_files,
    )

    _threads(threads)
    check_output_file(json_out, "--json")  # before the run, not after it
    if video is not None:
        check_output_dir(video, "--video")
    specs = classifier_specs(classifier)
    cfg = RolloutConfig(env=env, ckpt=str(ckpt), classifiers=specs, modes=modes, episodes=episodes, seed=seed,
                        sample_seeds=_ints(sample_seeds, "--sample-seeds"), vector=vector,
                        mapping=_mapping_option(mapping), max_triple=max_triple, confidence_threshold=confidence,
                        smoothing=smoothing, hold=hold, hold_up=hold_up, escalate=escalate,
                        escalate_triple=escalate_triple, frame_size=frame_size,
                        batched=not no_batch, max_steps=max_steps, action_steps=action_steps,
                        video_dir=str(video) if video else None, video_episodes=video_episodes, threads=threads,
                        device=device)
    bar = _Bar("rollout", quiet)
    try:
        result = run_rollouts(cfg, progress=bar)
    except RuntimeConfigError as exc:
        raise CliError(str(exc)) from None
    finally:
        bar.close()
    paths = write_result_files(result, json_out)
    if not quiet:
        typer.echo(time_table(result))
        typer.echo(success_table(result))
        typer.echo(frontier_table(result))
    typer.echo("wrote " + ", ".join(str(p) for p in paths))


@root.command("calibrate")
def calibrate_command(
    ckpt: Path = typer.Option(..., "--ckpt", help="Policy checkpoint folder."),
    classifier: str = typer.Option(..., "--classifier", help="Artifact folder whose mapping is calibrated."),
    env: str = typer.Option("pusht", "--env"),
    seeds: str = typer.Option("300000:50", "--seeds", help="Validation seeds START:COUNT (not the test seeds)."),
    test_seeds: str = typer.Option("100000:50", "--test-seeds", help="Test seeds the validation seeds must avoid."),
    tolerance: float = typer.Option(0.02, help="Allowed success loss against all-max (fraction: 0.02 = 2 points)."),
    min_share: float = typer.Option(0.0, "--min-share", help="Labels below this share of the all-max calls skip "
                                    "their search: cheapest candidate, the whole-mapping check decides."),
    margin_se: float = typer.Option(0.0, "--margin-se", help="Raise the floor by this many standard errors of a "
                                    "success-rate difference (1: within the tolerance with some confidence)."),
    backoff_slack: int = typer.Option(1, "--backoff-slack", min=0, help="Episodes a costlier back-off step "
                                      "must win back beyond the cheaper steps' best (1: a one-episode lead is noise)."),
    grid: str | None = typer.Option(None, help="Candidate triples, comma-separated (default: the ablation grid)."),
    mapping: str | None = typer.Option(None, help="Base mapping instead of the artifact's (preset, file, JSON)."),
    max_triple: str | None = typer.Option(None, help="The max triple (default: the base mapping's costliest)."),
    sample_seeds: str = typer.Option("0", "--sample-seeds"),
    vector: int = typer.Option(8, "--vector"),
    confidence: float | None = typer.Option(None),
    smoothing: str = typer.Option("none"),
    hold: int = typer.Option(2),
    escalate: str | None = typer.Option(None, help="Calibrate under this escalation (LABEL:N, as dasip rollout)."),
    escalate_triple: str | None = typer.Option(None, help="Triple of an escalated step (default: the max triple)."),
    frame_size: int = typer.Option(96),
    max_steps: int | None = typer.Option(None),
    action_steps: int | None = typer.Option(None, help=ACTION_STEPS_HELP),
    no_verify: bool = typer.Option(False, "--no-verify", help="Skip the final run of the whole new mapping."),
    json_out: Path | None = typer.Option(None, "--json", help="Write the evidence here."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Do not write the new mapping into the artifact."),
    journal: Path | None = typer.Option(None, "--journal", help="Record every finished run in this file; "
                                        "rerun the same command to resume an interrupted calibration."),
    threads: int | None = typer.Option(None),
    device: str = typer.Option("cpu"),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Cheapest triple per label within --tolerance of all-max success on validation seeds -> new mapping version."""
    from classifiers.artifact import ArtifactError, update_mapping
    from policy.runtime import CalibrationConfig, RuntimeConfigError, calibrate

    _threads(threads)
    if json_out is not None:
        check_output_file(json_out, "--json")
    (spec,) = classifier_specs([classifier])
    start, count = _seed_range(seeds, "--seeds")
    t_start, t_count = _seed_range(test_seeds, "--test-seeds")
    cfg = CalibrationConfig(env=env, ckpt=str(ckpt), classifier=spec, mapping=_mapping_option(mapping),
                            max_triple=max_triple, grid=[t for t in grid.split(",") if t.strip()] if grid else None,
                            seed=start, episodes=count, sample_seeds=_ints(sample_seeds, "--sample-seeds"),
                            tolerance=tolerance, min_share=min_share, margin_se=margin_se,
                            backoff_slack=backoff_slack, test_seed=t_start,
                            test_episodes=t_count,
                            verify=not no_verify,
                            vector=vector, confidence_threshold=confidence, smoothing=smoothing, hold=hold,
                            escalate=escalate, escalate_triple=escalate_triple,
                            frame_size=frame_size, max_steps=max_steps, action_steps=action_steps,
                            device=device, journal=journal)
    bar = _Bar("calibrate", quiet)
    try:
        out = calibrate(cfg, progress=bar)
    except RuntimeConfigError as exc:
        raise CliError(str(exc)) from None
    finally:
        bar.close()
    if not dry_run:
        note = (f"calibrated on {env} seeds {start}..{start + count - 1}, tolerance {tolerance:g}, "
                f"checkpoint {ckpt}")
        try:
            manifest = update_mapping(spec.source, out["mapping"], note=note)
        except ArtifactError as exc:
            raise CliError(str(exc)) from None
        out["written"] = {"artifact": spec.source, "mapping_version": manifest.mapping_version}
    if json_out is not None:
        write_text_atomic(json_out, json.dumps(out, indent=1) + "\n")
    if not quiet:
        base = out["base_mapping"]
        typer.echo(f"all-max success on validation seeds: {out['baseline']['success_rate']:.3f} "
                   f"({out['baseline']['n_success']}/{out['baseline']['episodes']})")
        for label, ev in out["labels"].items():
            typer.echo(f"  {label}: {base[label]} -> {ev['chosen']}  ({ev['reason']}; {len(ev['tried'])} tried)")
        for step in out.get("backoff") or []:
            typer.echo(f"  back-off round {step['round']}: {step['label']} {step['from']} -> {step['to']}: "
                       f"{step['n_success']}/{step['episodes']} {'pass' if step['passed'] else 'fail'}"
                       f"{', kept' if step['kept'] else ''}")
        if out["combined"] is not None:
            typer.echo(f"whole new mapping: success {out['combined']['success_rate']:.3f}, "
                       f"NFE/call {out['combined']['nfe_per_call']:.1f}")
        if out["replayed_runs"]:
            typer.echo(f"{out['replayed_runs']} of {out['runs']} runs replayed from {journal}")
    typer.echo(f"mapping {json.dumps(out['mapping'])}" + ("" if dry_run else
               f" written as version {out['written']['mapping_version']} of {spec.source}"))
