"""`dasip worker`, `dasip train cnn|resnet18|fewshot|lora`, `dasip export model`.

    dasip worker [--queues cpu,gpu] [--workers N]     a standalone worker (GPU box: --queues gpu)
    dasip train cnn --project P [--wait | --inline]   enqueue a training job (or run it here, with a progress bar)
    dasip export model ART-ID --out model.zip         copy an artifact out of the registry (zip or folder)
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

import typer

from app.cli.groups import (
    CliError,
    artifact,
    check_output_dir,
    check_output_file,
    database,
    export,
    open_db,
    root,
    train,
)
from app.core.config import get_settings
from app.core.db import Database
from app.jobs.config import JobConfigError, job_config
from app.models import JobWorker
from app.services import artifacts as artifact_service
from app.services.errors import ServiceError
from app.services.projects import get_project

# The rest of app.jobs (queues, service, worker) is imported inside the commands: it loads huey and redis,
# which `dasip --help` and the other commands do not need.

KIND_OF = {"cnn": "train-cnn", "resnet18": "train-resnet18", "fewshot": "fewshot-vlm", "lora": "lora-vlm"}


@root.command("worker")
def worker_cmd(
    queues: str = typer.Option("auto", "--queues", help="cpu, gpu or cpu,gpu (auto: cpu, plus gpu when CUDA is there)"),
    workers: int = typer.Option(1, "--workers", help="jobs this worker runs at the same time"),
) -> None:
    """Run a job worker until Ctrl-C / SIGTERM (running jobs then go back to the queue and resume later)."""
    from app.jobs.queues import QueueConfigError
    from app.jobs.worker import parse_queues, run_worker, setup_logging

    if workers < 1:
        raise CliError(f"--workers must be at least 1, got {workers}")
    try:
        chosen = parse_queues(None if queues == "auto" else queues)
        job_config(get_settings())  # a bad setting or database is the only line printed, not the last of a log
        open_db()
        setup_logging()
        run_worker(get_settings(), ",".join(chosen), workers)
    except (ValueError, JobConfigError, QueueConfigError) as exc:
        raise CliError(str(exc)) from None


def _param_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text  # a plain word: a string


def _params(project: str | None, snapshot: str | None, mapping: str | None, model: str | None,
            param: list[str], params_json: str | None, kind: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if params_json:
        try:
            loaded = json.loads(params_json)
        except json.JSONDecodeError as exc:
            raise CliError(f"--params: not valid JSON ({exc})") from None
        if not isinstance(loaded, dict):
            raise CliError("--params: must be a JSON object")
        out.update(loaded)
    for item in param:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise CliError(f"--param {item!r}: expected NAME=VALUE (VALUE is JSON or a plain word)")
        out[key.strip()] = _param_value(value)
    if project:
        out["project"] = project
    if snapshot:
        out["snapshot"] = snapshot
    if mapping:
        mp = Path(mapping)
        if mp.suffix == ".json" and mp.is_file():
            try:
                out["mapping"] = json.loads(mp.read_text())
            except json.JSONDecodeError as exc:
                raise CliError(f"--mapping {mapping}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
        else:
            out["mapping"] = mapping
    if model:
        if kind not in ("fewshot-vlm", "lora-vlm"):
            raise CliError("--model: only the fewshot and lora kinds take a model")
        out["model_path"] = str(Path(model).expanduser().resolve()) if Path(model).expanduser().exists() else model
    return out


def _summary_line(job: dict[str, Any]) -> str:
    parts = [f"job {job['id']} {job['status']}"]
    summary = (job.get("result") or {}).get("summary") or {}
    if job.get("artifacts"):
        parts.append(f"artifact {', '.join(job['artifacts'])}")
    if summary.get("accuracy") is not None:
        parts.append(f"{summary.get('split', 'test')} accuracy {summary['accuracy']:.3f} "
                     f"(majority {summary.get('baseline_accuracy') or 0:.3f}, n={summary.get('n')})")
    if job["status"] == "failed":
        parts.append(f"error: {job.get('error')}")
    return ": ".join(parts[:1]) + (": " + ", ".join(parts[1:]) if len(parts) > 1 else "")


def _bar(quiet: bool):  # type: ignore[no-untyped-def]
    if quiet or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=1000, unit="‰", bar_format="{l_bar}{bar}| {elapsed} {postfix}", file=sys.stderr)


def _run_inline(db, settings, job_id: int, quiet: bool) -> str | None:  # type: ignore[no-untyped-def]
    """Run the job in this process; Ctrl-C cancels it (cooperatively; a second Ctrl-C leaves at once)."""
    from app.jobs import service
    from app.jobs.executor import execute_job

    worker_id = f"inline:{socket.gethostname()}:{os.getpid()}"
    service.register_worker(db, JobWorker(id=worker_id, host=socket.gethostname(), pid=os.getpid(), queues=[]))
    bar = _bar(quiet)
    done = threading.Event()
    running: set[int] = set()
    cfg = job_config(settings)

    def beat() -> None:
        while not done.wait(cfg.heartbeat_s):
            with contextlib.suppress(Exception):  # the next beat may pass
                service.heartbeat(db, worker_id, sorted(running))

    def on_progress(fraction: float, message: str) -> None:
        if bar is not None:
            bar.n = int(1000 * fraction)
            if message:
                bar.set_postfix_str(message[:60], refresh=False)
            bar.refresh()
        elif message and not quiet:
            typer.echo(f"{100 * fraction:5.1f}%  {message}", err=True)

    previous = signal.getsignal(signal.SIGINT)

    def on_sigint(_signum, _frame) -> None:  # type: ignore[no-untyped-def]
        signal.signal(signal.SIGINT, previous)
        typer.echo("\ncancelling (Ctrl-C again to leave at once)...", err=True)
        with contextlib.suppress(ServiceError):  # finished meanwhile
            service.cancel_job(db, job_id, None, None)

    threading.Thread(target=beat, daemon=True).start()
    signal.signal(signal.SIGINT, on_sigint)
    try:
        return execute_job(db, settings, job_id, worker_id, on_progress=on_progress, running=running)
    finally:
        signal.signal(signal.SIGINT, previous)
        done.set()
        if bar is not None:
            bar.close()
        service.worker_stopped(db, worker_id)


def _wait(db, job_id: int, quiet: bool) -> dict[str, Any]:  # type: ignore[no-untyped-def]
    from app.jobs import service

    bar = _bar(quiet)
    last = ""
    try:
        while True:
            job = service.get_job(db, job_id, log_after=None)
            if bar is not None:
                bar.n = int(1000 * job["progress"])
                bar.set_postfix_str(f"{job['status']}: {job['message']}"[:70], refresh=False)
                bar.refresh()
            elif not quiet and job["message"] != last:
                last = job["message"]
                typer.echo(f"{100 * job['progress']:5.1f}%  {job['status']}: {last}", err=True)
            if job["finished"]:
                return job
            time.sleep(1.0)
    except KeyboardInterrupt:
        typer.echo(f"\nstopped waiting; job {job_id} goes on (cancel it on the Jobs page)", err=True)
        raise typer.Exit(130) from None
    finally:
        if bar is not None:
            bar.close()


def _param_lines(kind_name: str) -> list[str]:
    """The kind's parameters (its model's JSON schema, as the new-job form gets it): name, default, what."""
    from app.jobs.kinds import get_kind
    from app.jobs.registry import web_schema

    props = web_schema(get_kind(kind_name).config)["properties"]
    width = max(map(len, props))
    lines = []
    for name, prop in props.items():
        default = json.dumps(prop["default"]) if "default" in prop else "-"
        lines.append(f"{name:<{width}}  {default:<12}  {prop.get('description', '')}".rstrip())
    return lines


def _train(kind_short: str, project: str | None, snapshot: str | None, mapping: str | None, model: str | None,
           param: list[str], params_json: str | None, wait: bool, inline: bool, max_attempts: int | None,
           quiet: bool, list_params: bool) -> None:
    kind = KIND_OF[kind_short]
    if list_params:
        typer.echo("\n".join(_param_lines(kind)))
        return
    if wait and inline:
        raise CliError("--wait and --inline exclude each other (--inline always waits)")
    params = _params(project, snapshot, mapping, model, param, params_json, kind)
    with database() as db:
        _submit_and_follow(db, kind, params, wait, inline, max_attempts, quiet)


def _submit_and_follow(db: Database, kind: str, params: dict[str, Any], wait: bool, inline: bool,
                       max_attempts: int | None, quiet: bool) -> None:
    from app.jobs import service
    from app.jobs.queues import QueueConfigError
    from app.jobs.submit import submit_job

    settings = get_settings()
    try:
        job_id = submit_job(db, settings, kind, params, owner_id=None, via="cli", max_attempts=max_attempts,
                            enqueue=not inline)
    except (JobConfigError, QueueConfigError) as exc:
        raise CliError(str(exc)) from None
    job = service.get_job(db, job_id, log_after=None)
    if not inline and not any(w["alive"] and job["queue"] in w["queues"] for w in service.workers(db, settings)):
        # otherwise --wait would sit at "queued" with no sign why
        typer.echo(f"note: no worker is listening on the {job['queue']} queue now; start `dasip serve` or "
                   f"`dasip worker --queues {job['queue']}` (or use --inline)", err=True)
    if not (wait or inline):
        typer.echo(f"job {job_id} queued on the {job['queue']} queue ({kind}, snapshot {job['snapshot_id']}); "
                   f"follow it on /jobs/{job_id} or with --wait")
        return
    if inline:
        _run_inline(db, settings, job_id, quiet)
        job = service.get_job(db, job_id, log_after=None)
    else:
        job = _wait(db, job_id, quiet)
    typer.echo(_summary_line(job))
    if job["status"] != "succeeded":
        raise typer.Exit(1)


def _train_command(kind_short: str, help_text: str) -> None:
    vlm = kind_short in ("fewshot", "lora")

    def command(
        project: str = typer.Option(None, "--project", help="freeze this project's consensus labels and train on them"),
        snapshot: str = typer.Option(None, "--snapshot", help="train on an existing snapshot (snap-...)"),
        mapping: str = typer.Option(None, "--mapping", help="paper, paper-3level, or a JSON file label -> triple"),
        model: str = typer.Option(None, "--model", help="VLM kinds: a model folder (default DASIP_VLM_PATH)",
                                  hidden=not vlm),
        param: list[str] = typer.Option([], "--param", "-p", help="NAME=VALUE job parameter, VALUE JSON or a word "
                                                                  "(repeatable; --list-params names them)"),
        params_json: str = typer.Option(None, "--params", help="job parameters as one JSON object"),
        list_params: bool = typer.Option(False, "--list-params", help="list the kind's parameters with their "
                                                                      "defaults and exit"),
        wait: bool = typer.Option(False, "--wait", help="wait for the job and show its progress"),
        inline: bool = typer.Option(False, "--inline", help="run the job in this process (no worker needed)"),
        max_attempts: int = typer.Option(None, "--max-attempts", help="attempts before a lost worker fails it"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
    ) -> None:
        _train(kind_short, project, snapshot, mapping, model, param, params_json, wait, inline, max_attempts, quiet,
               list_params)

    command.__doc__ = (f"{help_text}\n\nEvery parameter of the job kind is a -p NAME=VALUE or a key of --params: "
                       f"`dasip train {kind_short} --list-params` lists them (the kind's JSON schema, GET "
                       "/api/jobs/kinds; docs/jobs.md).")
    train.command(kind_short)(command)


_train_command("cnn", "Train the paper's CNN on a label snapshot (job kind train-cnn).")
_train_command("resnet18", "Train a ResNet-18 on a label snapshot (job kind train-resnet18).")
_train_command("fewshot", "Build the few-shot VLM classifier from a label snapshot (job kind fewshot-vlm).")
_train_command("lora", "Fine-tune the VLM with LoRA on a label snapshot (job kind lora-vlm).")


@export.command("model")
def export_model(
    artifact_id: str = typer.Argument(..., help="artifact id (art-...)"),
    out: Path = typer.Option(..., "--out", help="a new .zip file or a new folder"),
    format: str = typer.Option("auto", "--format", help="zip, folder, or auto (zip when --out ends in .zip)"),
) -> None:
    """Copy a classifier artifact out of the registry (verified first)."""
    if format == "zip" or (format == "auto" and out.suffix == ".zip"):
        check_output_file(out, "--out")
    else:
        check_output_dir(out, "--out")
    with database() as db:
        path = artifact_service.export_artifact(db, get_settings(), artifact_id, out, format)
    typer.echo(f"{artifact_id} -> {path}")


@artifact.command("import")
def artifact_import(
    path: Path = typer.Argument(..., help="an artifact folder (manifest.json + files), e.g. checkpoints/pusht_cnn"),
    name: str = typer.Option(None, "--name", help="the name the registry shows"),
    project: str = typer.Option(None, "--project", help="the project it belongs to (optional)"),
) -> None:
    """Register an artifact made elsewhere (verified, copied into the data dir): rollouts and calibration can
    then name it from the web app."""
    with database() as db:
        project_id = None
        if project:
            with db.read() as session:
                project_id = get_project(session, project).id
        row = artifact_service.import_artifact(db, get_settings(), path, name=name, project_id=project_id)
    typer.echo(f"{row['id']}  {row['kind']}  {row['name']}")


@artifact.command("list")
def artifact_list(project: str = typer.Option(None, "--project")) -> None:
    """The registry, newest first: id, kind, mapping version, held-out accuracy, name."""
    with database() as db:
        rows = artifact_service.list_artifacts(db, project=project)
    for row in rows:
        acc = (row.get("metrics") or {}).get("accuracy")
        acc_text = "-" if acc is None else f"{acc:.3f}"
        typer.echo(f"{row['id']}  {row['kind']:<12} v{row['mapping_version']}  {acc_text}  {row['name']}")
