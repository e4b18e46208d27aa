"""The ``import`` job kind: an uploaded dataset imported in the background (the Import page's large files).

The upload route saves and checks the file first (type, size, project, a zip's directory: answered while the
sender waits, as 4xx), then submits this job naming the upload by its token. Web clients cannot submit it
through ``POST /api/jobs``: every parameter, the upload token first, is set only by the server (``not_from_web``).

On its first attempt the runner moves the upload into the job's checkpoint folder, so the executor removes it
when the job ends however it ends (succeeded, failed, cancelled), and a requeued attempt (a worker that stopped
or died) finds it there and imports afresh: an import is one transaction, so a lost attempt left no rows. An
upload whose job was cancelled before it ran is removed by the reaper's sweep (app.services.imports).
"""

from __future__ import annotations

import shutil
from typing import Any, Literal

from sqlmodel import select

from app.jobs.context import JobContext
from app.jobs.registry import JobKind, Prepared, SubmitContext, not_from_web
from app.models import Job, JobStatus, Project
from app.services import imports as import_service
from app.services.errors import Invalid
from policy.configs import Config

KIND = "import"
Suffix = Literal[tuple(sorted(import_service.UPLOAD_SUFFIXES))]  # type: ignore[valid-type]


class ImportJob(Config):
    """What the upload route hands the job; a web request sets none of it."""

    upload: str = not_from_web(..., min_length=1, max_length=200, description="the saved upload's token")
    project: str = not_from_web(..., min_length=1, max_length=200)
    filename: str = not_from_web(..., min_length=1, max_length=500)
    suffix: Suffix = not_from_web(...)
    every: int = not_from_web(5, ge=1, le=100000)
    adaptive: bool = not_from_web(True)
    create: bool = not_from_web(False)


def _prepare(params: ImportJob, ctx: SubmitContext) -> Prepared:
    if ctx.via == "api":
        raise Invalid("import jobs start from an upload: POST /api/projects/{project}/imports with background=true "
                      "(the Import page does it for large files)")
    import_service.upload_folder(ctx.settings, params.upload)  # a token, never a path
    with ctx.db.read() as session:
        project = session.exec(select(Project).where(Project.name == params.project)).first()
    if project is None and not params.create:
        raise Invalid(f"params.project: no project {params.project!r}")
    note = f"importing {params.filename!r} into project {params.project!r}" + (
        " (created by the import if missing)" if params.create else "")
    return Prepared(params, "cpu", project_id=project.id if project is not None else None, notes=[note])


def _run(params: ImportJob, ctx: JobContext) -> dict[str, Any]:
    saved = import_service.SavedUpload(params.upload, params.filename, params.suffix)
    folder = ctx.checkpoint_dir / "upload"
    waiting = import_service.upload_folder(ctx.settings, saved.token)
    if not folder.is_dir():
        if not waiting.is_dir():
            raise Invalid(f"{saved.display}: the uploaded file is gone from the server (removed before the job ran)")
        shutil.move(str(waiting), str(folder))  # a rename on the data dir's file system
    result = import_service.import_saved(
        ctx.db, ctx.settings, params.project, saved, folder, every=params.every,
        adaptive=params.adaptive, created_by=ctx.owner_id, limit=ctx.settings.upload_max_bytes,
        create=params.create, progress=lambda f, m: ctx.progress(0.98 * f, m), check=ctx.check_stop,
    )
    ctx.progress(1.0, f"{saved.display}: {result.episodes} episodes, {result.frames} frames "
                      f"({result.new_images} new images) in project {result.project}")
    return {**result.as_dict(), "file": saved.display}


def waiting_uploads(db: Any) -> set[str]:
    """Tokens of the uploads that import jobs not yet finished still need (the sweep keeps them)."""
    live = (JobStatus.queued.value, JobStatus.running.value)
    with db.read() as session:
        params = session.exec(select(Job.params).where(Job.kind == KIND, Job.status.in_(live))).all()  # type: ignore[attr-defined]
    return {str(p.get("upload")) for p in params if isinstance(p, dict) and p.get("upload")}


IMPORT = JobKind(
    name=KIND, title="Dataset import",
    description="Imports an uploaded dataset file into a project (episodes, frames to label) in the background; "
                "started by the Import page or POST /api/projects/{project}/imports with background=true.",
    config=ImportJob,
    prepare=_prepare, runner=_run, form=False,
)
