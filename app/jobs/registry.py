"""Job kinds: what a kind takes (parameters), where it runs (queue) and its runner; parameter checks.

A kind is a ``JobKind`` constant in a module of app.jobs.kinds, listed in ``app.jobs.kinds.KINDS`` (the one
catalogue; ``get_kind``/``all_kinds`` live there). Its parameters are a pydantic model (policy.configs.Config):
the model validates a request, its JSON schema draws the new-job form (GET /api/jobs/kinds), and the runner
gets an instance of it::

    from app.jobs.registry import JobKind, Prepared, not_from_web

    class MyParams(Config):
        project: str
        steps: int = Field(10, ge=1, description="...")
        resolved: str | None = not_from_web()                      # set by prepare(), never by a request

    def run_my_kind(params: MyParams, ctx: JobContext) -> dict:   # the runner, on a worker
        ctx.progress(0.5, "half way")                              # fraction 0..1 + message (also a log line)
        if ctx.should_stop(): ...                                  # or ctx.check_stop(): raises JobCancelled
        ctx.add_artifact(folder)                                    # a classifier artifact folder in ctx.work_dir
        return {"summary": ...}                                     # the job's result (JSON)

    MY_KIND = JobKind(
        name="my-kind", title="My kind", description="...", config=MyParams, runner=run_my_kind,
        prepare=None,          # optional: (params, SubmitContext) -> Prepared (resolve ids, pick the queue)
        queue="cpu",
    )                                                              # and MY_KIND added to app.jobs.kinds.KINDS

Parameters are checked when the job is submitted (unknown names, types, ranges), so a bad request is a 422
naming ``params.<name>``, never a failed job; what is stored is the model's JSON (with what prepare() added),
and it is validated again when a worker loads it. A field marked ``not_from_web()`` is accepted only from the
CLI or set by prepare() (e.g. a server-side path): requests from the web name things by id only. A field
marked ``form=False`` (``Field(json_schema_extra={"form": False})``) is left to the form's JSON box. A model
with many parameters names the main ones, ``model_config = main_fields("project", "epochs", ...)``: the form
shows those and puts the others under "More parameters".
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pydantic import ConfigDict, Field, ValidationError

from app.models import Role
from app.services.errors import Invalid
from policy.configs import Config, one_line

if TYPE_CHECKING:
    from app.core.config import Settings
    from app.core.db import Database
    from app.jobs.context import JobContext


@dataclass
class SubmitContext:
    """What prepare() may use: the database, the settings, who asks and through what ("api" or "cli")."""

    db: Database
    settings: Settings
    user_id: int | None
    via: str = "api"


@dataclass
class Prepared:
    """prepare()'s answer: the params to store (ids resolved, defaults filled) and where the job runs."""

    params: Config  # stored as its JSON
    queue: str = "cpu"
    project_id: int | None = None
    snapshot_id: str | None = None
    notes: list[str] = field(default_factory=list)  # first log lines of the job (e.g. "snapshot created")


Runner = Callable[[Any, "JobContext"], dict[str, Any] | None]
Prepare = Callable[[Any, SubmitContext], Prepared]


def not_from_web(default: Any = None, **kw: Any) -> Any:
    """A field a web request may not set (a server path, or what prepare() resolves); the form never shows it."""
    return Field(default, json_schema_extra={"api": False}, **kw)


def main_fields(*names: str) -> ConfigDict:
    """A kind's params config whose schema lists the fields `names` first, in that order, and marks every other
    one advanced (``"form": "advanced"``: the form groups them under "More parameters")."""

    def mark(schema: dict[str, Any], _model: type) -> None:
        props = schema.get("properties", {})
        for name, prop in props.items():
            if name not in names and "form" not in prop:
                prop["form"] = "advanced"
        schema["properties"] = {**{n: props[n] for n in names if n in props}, **props}

    return ConfigDict(json_schema_extra=mark)


def _web_fields(config: type[Config]) -> set[str]:
    return {name for name, info in config.model_fields.items()
            if not (isinstance(info.json_schema_extra, dict) and info.json_schema_extra.get("api") is False)}


def web_schema(config: type[Config]) -> dict[str, Any]:
    """The model's JSON schema without the fields a web request may not set (what the new-job form draws)."""
    schema = config.model_json_schema()
    keep = _web_fields(config)
    schema["properties"] = {k: v for k, v in schema.get("properties", {}).items() if k in keep}
    schema["required"] = [k for k in schema.get("required", []) if k in keep]
    return schema


@dataclass(frozen=True)
class JobKind:
    name: str
    title: str
    runner: Runner
    config: type[Config]  # the parameters' model
    description: str = ""
    prepare: Prepare | None = None
    queue: str = "cpu"  # when prepare() does not choose
    role: Role = Role.researcher  # who may start it from the web
    max_attempts: int | None = None  # None: DASIP_JOB_MAX_ATTEMPTS
    produces_artifacts: bool = False
    form: bool = True  # offered on the new-job form (False: started elsewhere, e.g. imports by the Import page)

    def describe(self) -> dict[str, Any]:
        return {"kind": self.name, "title": self.title, "description": self.description, "queue": self.queue,
                "schema": web_schema(self.config), "produces_artifacts": self.produces_artifacts, "form": self.form}

    def load(self, params: Mapping[str, Any]) -> Config:
        """Stored params as the runner takes them: an instance of the model, validated again."""
        return self.config.parse(params)


# ------------------------------------------------------------------------------------------- validation


def _check_config(kind: JobKind, config: type[Config], raw: Mapping[str, Any], via: str) -> Config:
    names = config.field_names()
    web = _web_fields(config)
    unknown = sorted(set(raw) - names)
    if unknown:
        raise Invalid(f"params: unknown parameter(s) {', '.join(unknown)} for {kind.name} "
                      f"(known: {', '.join(sorted(web if via == 'api' else config.model_fields))})")
    if via == "api":
        hidden = sorted(n for n in raw if n in config.model_fields and n not in web)
        if hidden:
            raise Invalid(f"params.{hidden[0]}: cannot be set through the web API (use the CLI on the server)")
    try:
        return config.model_validate(dict(raw))
    except ValidationError as exc:
        raise Invalid(one_line(exc, "params.")) from None


def check_params(kind: JobKind, raw: Any, via: str = "api") -> Config:
    """The kind's parameters from a request as an instance of its model: unknown names refused, defaults
    filled, values checked; a field a web request may not set is refused when `via` is "api"."""
    if raw is None:
        raw = {}
    if not isinstance(raw, Mapping):
        raise Invalid("params: must be an object")
    return _check_config(kind, kind.config, raw, via)
