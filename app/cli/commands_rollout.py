"""`dasip rollout` (compare modes in closed loop) and `dasip calibrate` (a new mapping version for an artifact).

The app side of policy/runtime: classifier artifacts are loaded here with `classifiers.load_artifact` and
handed to the runtime with their manifest's mapping (policy never imports classifiers). policy.runtime is
imported inside the commands: it loads torch, which `dasip --help` and the other commands do not need.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import typer

from app.cli.groups import CliError, check_output_dir, check_output_file, root
from app.cli.options import cli_message, config_options
from app.cli.specs import classifier_specs
from app.core.files import write_text_atomic
from policy.runtime.config import CalibrationConfig, RolloutConfig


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


SHARDS_HELP = ("Split the run into N shards (env seeds x inference seeds): a job on the queue when --ckpt and "
               "--classifier are registry ids (pol-/repo-, art-) and a worker is up, else N local processes.")


def _registry(ckpt: str, classifiers: list[str]) -> bool:
    """--ckpt and --classifier name registry ids (not folders here): the run can go to the queue."""
    return (not Path(ckpt).exists() and ckpt.startswith(("pol-", "repo-"))
            and all(c.startswith("art-") and not Path(c).exists() for c in classifiers))


def _queue_or_folders(ckpt: str, classifiers: list[str], quiet: bool) -> tuple[Any, str, list[str]]:
    """(database when a live cpu worker will take a job, else None; the checkpoint and artifact folders)."""
    from app.cli.groups import database
    from app.core.config import get_settings
    from app.jobs import service
    from app.services.artifacts import artifact_folder
    from app.services.errors import ServiceError
    from app.services.policies import policy_folder

    settings = get_settings()
    with database() as db:
        try:
            if any(w["alive"] and "cpu" in w["queues"] for w in service.workers(db, settings)):
                return db, ckpt, classifiers
            folders = [str(artifact_folder(db, settings, c)) for c in classifiers]
            ckpt_dir = str(policy_folder(db, settings, ckpt, verify=True))
        except ServiceError as exc:
            raise CliError(exc.message) from None
    if not quiet:
        typer.echo("note: no worker is listening on the cpu queue: the shards run in local processes", err=True)
    return None, ckpt_dir, folders


def _submit(db: Any, kind: str, params: dict[str, Any], quiet: bool) -> dict[str, Any]:
    """Submit a sharded job, follow it to its end; its finished job dict (exit 1 unless it succeeded)."""
    from app.cli.commands_jobs import _summary_line, _wait
    from app.core.config import get_settings
    from app.jobs.submit import submit_job
    from app.services.errors import ServiceError

    try:
        job_id = submit_job(db, get_settings(), kind, params, owner_id=None, via="cli")
    except ServiceError as exc:
        raise CliError(exc.message) from None
    if not quiet:
        typer.echo(f"job {job_id} ({kind}, {params['shards']} shards) queued; follow it on /rollouts/{job_id}",
                   err=True)
    job = _wait(db, job_id, quiet)
    typer.echo(_summary_line(job))
    if job["status"] != "succeeded":
        raise typer.Exit(1)
    return job


SEEDS = {"inference_seeds": ("--sample-seeds",), "confidence_threshold": ("--confidence",)}
PARSERS = {"mapping": lambda text, label: _mapping_option(text)}


def _local_rollout(settings: RolloutConfig, ckpt: str, classifiers: list[str], shards: int, video: Path | None,
                   quiet: bool) -> dict[str, Any]:
    """The run in this process, or in `shards` local processes (app.cli.local_shards), pooled."""
    from app.cli.local_shards import LocalShards
    from policy.runtime import RuntimeConfigError, run_rollouts, sharded_rollouts

    specs = classifier_specs(classifiers)  # a bad artifact is an error before anything runs
    bar = _Bar("rollout", quiet)
    try:
        if shards == 1:
            return run_rollouts(settings, ckpt, specs, video_dir=video, progress=bar)
        with LocalShards(shards, ckpt, classifiers, settings.threads, bar) as pool:
            started = time.perf_counter()
            result = sharded_rollouts(settings, shards, pool.rollouts(video, settings))
        result["wall_s"] = time.perf_counter() - started
        return result
    except RuntimeConfigError as exc:
        raise _cli(exc, rollout_command) from None
    finally:
        bar.close()


@root.command("rollout")
@config_options(RolloutConfig, names=SEEDS, flags={"batched": "--batched/--no-batch"}, parsers=PARSERS)
def rollout_command(
    settings: RolloutConfig,
    ckpt: Path = typer.Option(..., "--ckpt", help="Policy checkpoint folder."),
    classifier: list[str] = typer.Option([], "--classifier", help="Artifact folder, or NAME=FOLDER (repeat)."),
    json_out: Path = typer.Option(..., "--json", help="Result JSON (CSV files are written beside it)."),
    video: Path | None = typer.Option(None, "--video", help="Folder for episode videos with label and triple."),
    shards: int = typer.Option(1, "--shards", min=1, max=64, help=SHARDS_HELP),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar and no tables."),
) -> None:
    """Roll out a policy in every mode on the same seeds; write JSON + CSV and print the paper's tables (time,
    success, and the fixed-budget frontier).

    Every setting of policy.runtime.RolloutConfig is an option (docs/runtime.md); --config FILE.json reads
    them from a file (a result JSON reruns its configuration) and the options given override it."""
    from policy.runtime import (
        frontier_table,
        success_table,
        time_table,
        write_result_files,
    )

    check_output_file(json_out, "--json")  # before the run, not after it
    if video is not None:
        check_output_dir(video, "--video")
    result = None
    ckpt_text, folders = str(ckpt), list(classifier)
    if shards > 1 and _registry(ckpt_text, folders):
        db, ckpt_text, folders = _queue_or_folders(ckpt_text, folders, quiet)
        if db is not None:
            if video is not None:
                raise CliError("--video: a queued run keeps its videos on its result page (/rollouts/ID); "
                               "leave --video out")
            params = {**settings.model_dump(mode="json"), "policy": ckpt_text, "classifiers": folders,
                      "shards": shards}
            job = _submit(db, "rollout", params, quiet)
            from app.core.config import get_settings

            result = json.loads((get_settings().data_dir / "rollouts" / str(job["id"]) / "result.json").read_text())
    if result is None:
        result = _local_rollout(settings, ckpt_text, folders, shards, video, quiet)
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
    shards: int = typer.Option(1, "--shards", min=1, max=64, help=SHARDS_HELP),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Cheapest triple per label within --tolerance of all-max success on validation seeds -> new mapping version.

    Every setting of policy.runtime.CalibrationConfig is an option (docs/runtime.md); --config FILE.json reads
    them from a file and the options given override it."""
    from classifiers.artifact import ArtifactError, update_mapping
    from policy.runtime import RuntimeConfigError, calibrate

    if json_out is not None:
        check_output_file(json_out, "--json")
    start, count = settings.seed, settings.episodes
    ckpt_text, folder = str(ckpt), classifier
    if shards > 1 and _registry(ckpt_text, [classifier]):
        db, ckpt_text, folders = _queue_or_folders(ckpt_text, [classifier], quiet)
        if db is not None:
            _calibrate_on_queue(db, settings, ckpt_text, classifier, shards, dry_run, journal, json_out, quiet)
            return
        folder = folders[0]
    (spec,) = classifier_specs([folder])
    bar = _Bar("calibrate", quiet)
    try:
        if shards == 1:
            out = calibrate(settings, ckpt_text, spec, journal=journal, progress=bar)
        else:
            from app.cli.local_shards import LocalShards
            from policy.runtime import calibration_runs

            with LocalShards(shards, ckpt_text, [folder], settings.threads) as pool:
                out = calibrate(settings, ckpt_text, spec, journal=journal, progress=bar,
                                runs_via=calibration_runs(settings, shards, pool.calibrations()))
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
        _print_calibration(out, journal)
    typer.echo(f"mapping {json.dumps(out['mapping'])}" + ("" if dry_run else
               f" written as version {out['written']['mapping_version']} of {spec.source}"))


def _calibrate_on_queue(db, settings: CalibrationConfig, ckpt: str, classifier: str, shards: int,  # type: ignore[no-untyped-def]
                        dry_run: bool, journal: Path | None, json_out: Path | None, quiet: bool) -> None:
    """A sharded calibration of registry ids as a job on the queue, waited for; its evidence as the local run's."""
    if journal is not None:
        raise CliError("--journal: a queued calibration keeps its own journal; leave --journal out")
    params = {**settings.model_dump(mode="json"), "policy": ckpt, "classifier": classifier, "shards": shards,
              "dry_run": dry_run}
    job = _submit(db, "calibrate", params, quiet)
    from app.core.config import get_settings

    out = json.loads((get_settings().data_dir / "rollouts" / str(job["id"]) / "calibration.json").read_text())
    if json_out is not None:
        write_text_atomic(json_out, json.dumps(out, indent=1) + "\n")
    typer.echo(f"mapping {json.dumps(out['mapping'])}" + ("" if out.get("written") is None else
               f" written as version {out['written']['mapping_version']} of {classifier}"))


def _print_calibration(out: dict, journal: Path | None) -> None:
    """What the calibration found, label by label, for a person at the terminal."""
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
