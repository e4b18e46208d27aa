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

from app.cli.groups import CliError, check_output_dir, check_output_file, root
from app.cli.options import cli_message, config_options
from app.core.files import write_text_atomic
from policy.runtime.config import CalibrationConfig, RolloutConfig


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
    # inline JSON is not a path (a long one would make is_file() raise "File name too long")
    is_file = not text.lstrip().startswith("{") and path.is_file()
    raw = path.read_text() if is_file else text
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as exc:
        where = str(path) if is_file else "--mapping"
        raise CliError(f"{where}: not a preset ({', '.join(MAPPING_PRESETS)}), a JSON file or JSON ({exc.msg})"
                       ) from None
    if isinstance(data, dict) and isinstance(data.get("mapping"), dict):
        data = data["mapping"]  # a calibration result file
    if not isinstance(data, dict):
        raise CliError("--mapping: expected an object of label -> triple")
    return {str(k): v for k, v in data.items()}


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


def _cli(exc: Exception, command: Any) -> CliError:
    """A runtime configuration error as one line naming the option ('episodes: ...' -> '--episodes: ...')."""
    return CliError(cli_message(str(exc), command.option_labels))


SEEDS = {"inference_seeds": ("--sample-seeds",), "confidence_threshold": ("--confidence",)}
PARSERS = {"mapping": lambda text, label: _mapping_option(text)}


@root.command("rollout")
@config_options(RolloutConfig, names=SEEDS, flags={"batched": "--batched/--no-batch"}, parsers=PARSERS)
def rollout_command(
    settings: RolloutConfig,
    ckpt: Path = typer.Option(..., "--ckpt", help="Policy checkpoint folder."),
    classifier: list[str] = typer.Option([], "--classifier", help="Artifact folder, or NAME=FOLDER (repeat)."),
    json_out: Path = typer.Option(..., "--json", help="Result JSON (CSV files are written beside it)."),
    video: Path | None = typer.Option(None, "--video", help="Folder for episode videos with label and triple."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar and no tables."),
) -> None:
    """Roll out a policy in every mode on the same seeds; write JSON + CSV and print the paper's tables (time,
    success, and the fixed-budget frontier).

    Every setting of policy.runtime.RolloutConfig is an option (docs/runtime.md); --config FILE.json reads
    them from a file (a result JSON reruns its configuration) and the options given override it."""
    from policy.runtime import (
        RuntimeConfigError,
        frontier_table,
        run_rollouts,
        success_table,
        time_table,
        write_result_files,
    )

    check_output_file(json_out, "--json")  # before the run, not after it
    if video is not None:
        check_output_dir(video, "--video")
    specs = classifier_specs(classifier)
    bar = _Bar("rollout", quiet)
    try:
        result = run_rollouts(settings, str(ckpt), specs, video_dir=video, progress=bar)
    except RuntimeConfigError as exc:
        raise _cli(exc, rollout_command) from None
    finally:
        bar.close()
    paths = write_result_files(result, json_out)
    if not quiet:
        typer.echo(time_table(result))
        typer.echo(success_table(result))
        typer.echo(frontier_table(result))
    typer.echo("wrote " + ", ".join(str(p) for p in paths))


def _seed_sugar(given: dict[str, Any], options: dict[str, Any]) -> None:
    """--seeds / --test-seeds START:COUNT: the validation and test seed ranges as seed + episodes."""
    for option, first, count in (("seeds", "seed", "episodes"), ("test_seeds", "test_seed", "test_episodes")):
        text = options.pop(option)
        if text is not None:
            given[first], given[count] = _seed_range(text, f"--{option.replace('_', '-')}")


@root.command("calibrate")
@config_options(CalibrationConfig, names=SEEDS, flags={"verify": "--verify/--no-verify"}, parsers=PARSERS,
                sugar=_seed_sugar)
def calibrate_command(
    settings: CalibrationConfig,
    ckpt: Path = typer.Option(..., "--ckpt", help="Policy checkpoint folder."),
    classifier: str = typer.Option(..., "--classifier", help="Artifact folder whose mapping is calibrated."),
    seeds: str | None = typer.Option(None, "--seeds", help="Validation seeds START:COUNT or FIRST-LAST (not the "
                                     "test seeds) [default: 300000:50]; or --seed and --episodes."),
    test_seeds: str | None = typer.Option(None, "--test-seeds", help="Test seeds the validation seeds must avoid "
                                          "[default: 100000:50]; or --test-seed and --test-episodes."),
    json_out: Path | None = typer.Option(None, "--json", help="Write the evidence here."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Do not write the new mapping into the artifact."),
    journal: Path | None = typer.Option(None, "--journal", help="Record every finished run in this file; "
                                        "rerun the same command to resume an interrupted calibration."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Cheapest triple per label within --tolerance of all-max success on validation seeds -> new mapping version.

    Every setting of policy.runtime.CalibrationConfig is an option (docs/runtime.md); --config FILE.json reads
    them from a file and the options given override it."""
    from classifiers.artifact import ArtifactError, update_mapping
    from policy.runtime import RuntimeConfigError, calibrate

    if json_out is not None:
        check_output_file(json_out, "--json")
    (spec,) = classifier_specs([classifier])
    start, count = settings.seed, settings.episodes
    bar = _Bar("calibrate", quiet)
    try:
        out = calibrate(settings, str(ckpt), spec, journal=journal, progress=bar)
    except RuntimeConfigError as exc:
        raise _cli(exc, calibrate_command) from None
    finally:
        bar.close()
    if not dry_run:
        note = (f"calibrated on {settings.env} seeds {start}..{start + count - 1}, tolerance "
                f"{settings.tolerance:g}, checkpoint {ckpt}")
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
