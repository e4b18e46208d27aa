"""The ``policy-train`` job kind: the trainer of ``dasip policy train`` (policy.train.train) as a background job.

Its params are the trainer's own configuration (policy.train.TrainConfig) plus the data it names and a name
for the checkpoint; the form, the 422s and the trainer all use that model.

Training data are episode stores of the data dir's ``datasets/``: named directly (``datasets``: folder names,
e.g. the ``store_dir`` of an import) or through a project (``project``: every store imported into it). They are
checked on submission (a store without state/action arrays cannot train a policy: 422 naming the parameter).

Resumable state lives in the job's checkpoint folder (``ctx.checkpoint_dir``), so a requeued job (lost worker,
graceful stop) continues where it stopped; cancel is checked before every optimiser step. The finished
checkpoint is written in the attempt's work folder and renamed into ``policies/<id>/`` as the runner's last
step (app.services.policies), listed once the job is succeeded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field
from sqlmodel import select

from app.jobs.context import JobContext
from app.jobs.registry import JobKind, Prepared, SubmitContext
from app.models import Dataset, Project
from app.services.errors import Invalid
from app.services.policies import STORE_NAME_RE, publish_policy
from policy.run_config import TrainConfig


class PolicyTrainJob(TrainConfig):
    """A policy-train job: the trainer's settings plus the episode stores it reads and the checkpoint's name."""

    project: str | None = Field(None, min_length=1, max_length=200,
                                description="use every episode store imported into this project")
    datasets: list[str] = Field([], max_length=100,
                                description="episode store folder names in the data dir's datasets/")
    name: str | None = Field(None, min_length=1, max_length=200,
                             description="a name for the checkpoint (default: obs, interpolant, data, job)")
    checkpoint_every: int = Field(10, ge=1, le=100000, description="epochs between resumable checkpoints (a "
                                                                   "requeued job resumes from the last one)")
    threads: int | None = Field(None, ge=1, le=256, description="torch threads")


def _check_store(settings: Any, name: str, where: str) -> None:
    from policy.episodes import EpisodeFormatError, EpisodeStore

    if not STORE_NAME_RE.match(name):
        raise Invalid(f"{where}: {name!r} must be the plain name of an episode store in the data dir's datasets/")
    folder = settings.datasets_dir / name
    try:
        store = EpisodeStore.open(folder)
    except (EpisodeFormatError, OSError, ValueError):
        raise Invalid(f"{where}: no episode store {name!r} in the data dir's datasets/") from None
    missing = [k for k in ("state", "action") if k not in store.keys]
    if missing:
        raise Invalid(f"{where}: episode store {name!r} has no {' or '.join(missing)} array (a policy learns "
                      "from states and actions; image-only imports cannot train one)")


def _prepare(params: PolicyTrainJob, ctx: SubmitContext) -> Prepared:
    stores = list(params.datasets)
    project_id = None
    for i, name in enumerate(stores):
        _check_store(ctx.settings, name, f"params.datasets[{i}]")
    if params.project:
        with ctx.db.read() as session:
            project = session.exec(select(Project).where(Project.name == params.project)).first()
            if project is None:
                raise Invalid(f"params.project: no project {params.project!r}")
            project_id = project.id
            dirs = [d.store_dir for d in session.exec(select(Dataset).where(Dataset.project_id == project.id)
                                                      .order_by(Dataset.id)).all()]
        if not dirs:
            raise Invalid(f"params.project: project {params.project!r} has no imported episodes")
        for name in dirs:
            _check_store(ctx.settings, name, "params.project")
            if name not in stores:
                stores.append(name)
    if not stores:
        raise Invalid("params: give datasets (episode stores of the data dir) or a project whose episodes to use")
    notes = [f"training on {len(stores)} episode store(s): {', '.join(stores)}"]
    return Prepared(params.model_copy(update={"datasets": stores}), "cpu", project_id=project_id, notes=notes)


def _run(params: PolicyTrainJob, ctx: JobContext) -> dict[str, Any]:
    from policy.configuration_sip import SIPConfigError
    from policy.dataset import DatasetError
    from policy.normalize import NormalizerError
    from policy.train import TRAIN_STATE_NAME, TrainingError, train

    if params.threads:
        import torch

        torch.set_num_threads(params.threads)
    cfg = TrainConfig(**params.model_dump(include=set(TrainConfig.model_fields)))
    data = [str(ctx.settings.datasets_dir / name) for name in params.datasets]
    for path in data:
        if not Path(path).is_dir():
            raise FileNotFoundError(f"episode store {Path(path).name!r} is gone from the data dir's datasets/")
    resume = (ctx.checkpoint_dir / TRAIN_STATE_NAME).is_file()
    if resume:
        ctx.log("resuming the training run saved in the job's checkpoint folder")
    out = ctx.work_dir / "policy"
    try:
        result = train(data, out, cfg, progress=lambda f, m: ctx.progress(0.98 * f, m), should_stop=ctx.should_stop,
                       checkpoint_dir=ctx.checkpoint_dir, resume=resume)
    except (DatasetError, SIPConfigError, NormalizerError) as exc:
        raise TrainingError(str(exc)) from None
    name = params.name or (f"{params.obs_type} {params.interpolant}/{params.target} · "
                           f"{', '.join(params.datasets)[:80]} · job {ctx.job_id}")
    train_info = {"epochs": result.epochs, "steps": result.steps, "final_loss": result.final_loss,
                  "parameters": result.n_parameters, "seconds": result.elapsed_s, "datasets": params.datasets,
                  "seed": params.seed}
    policy_id = publish_policy(ctx.settings, out, name=name, source="job", job_id=ctx.job_id,
                               extra={"train": train_info})
    ctx.progress(1.0, f"checkpoint {policy_id}: {result.epochs} epochs, final loss {result.final_loss:.4f}")
    return {"policy": policy_id, "train": train_info}


POLICY_TRAIN = JobKind(
    name="policy-train", title="SIP policy training",
    description="Trains a stochastic interpolant policy on episode stores (the trainer of `dasip policy train`); "
                "the checkpoint appears under Rollouts once the job succeeds.",
    config=PolicyTrainJob,
    prepare=_prepare, runner=_run,
)
