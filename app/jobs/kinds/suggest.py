"""The ``suggest`` job kind: a project's suggester artifact labels every frame (app.services.suggestions).

Started when a researcher attaches an artifact or asks for a refresh, and by active learning after each retrain
(app.jobs.active_learning). The artifact must be the project's suggester when the job starts and still when it
writes: a job for an artifact that was replaced meanwhile writes nothing.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field

from app.jobs.context import JobContext
from app.jobs.registry import JobKind, Prepared, SubmitContext
from app.models import SuggestionSource
from app.services import suggestions as suggestion_service
from app.services.errors import Invalid, NotFound
from app.services.projects import get_project
from policy.configs import Config


class SuggestParams(Config):
    project: str = Field(..., min_length=1, max_length=200, description="project name")
    artifact: str | None = Field(None, min_length=1, max_length=32,
                                 description="artifact id (default: the project's suggester)")


def _prepare(params: SuggestParams, ctx: SubmitContext) -> Prepared:
    with ctx.db.read() as session:
        try:
            project = get_project(session, params.project)
        except NotFound:
            raise Invalid(f"params.project: no project {params.project!r}") from None
        setting = suggestion_service.get_suggester(session, project)
        attached = setting.artifact_id
        artifact = params.artifact or attached
        if artifact is None and setting.source == SuggestionSource.difficulty.value:
            raise Invalid(f"params.artifact: project {project.name!r} suggests from the policy's difficulty labels, "
                          "which no job computes: import the labels file again to change them")
        if artifact is None:
            raise Invalid(f"params.artifact: project {project.name!r} has no suggester artifact; attach one first")
        if artifact != attached:
            raise Invalid(f"params.artifact: {artifact} is not the suggester of project {project.name!r} "
                          f"({attached or 'none'}); attach it first")
        suggestion_service.check_artifact(ctx.db, ctx.settings, session, project, artifact)
    out = params.model_copy(update={"project": project.name, "artifact": artifact})
    return Prepared(out, "cpu", project_id=project.id,
                    notes=[f"suggestions of artifact {artifact} for project {project.name}"])


def _run(params: SuggestParams, ctx: JobContext) -> dict[str, Any]:
    result = suggestion_service.compute_suggestions(ctx.db, ctx.settings, params.project, str(params.artifact),
                                                    progress=ctx.progress, should_stop=ctx.should_stop)
    if not result["written"]:
        ctx.log(f"artifact {params.artifact} is no longer the suggester of {params.project}: nothing written", "warn")
    return result


SUGGEST = JobKind(
    name="suggest", title="Machine suggestions",
    description="The project's suggester artifact labels every frame (label and confidence, never a vote).",
    config=SuggestParams, prepare=_prepare, runner=_run, form=False,
)
