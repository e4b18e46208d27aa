"""Job kinds: a registry of kind name -> what it takes (parameters), where it runs (queue) and its runner.

A kind is registered once at import time (app.jobs.kinds imports the built-in ones). Its parameters are a
pydantic model (policy.configs.Config): the model validates a request, its JSON schema draws the new-job form
(GET /api/jobs/kinds), and the runner gets an instance of it::

    from app.jobs.registry import JobKind, Prepared, not_from_web, register_kind

    class MyParams(Config):
        project: str
        steps: int = Field(10, ge=1, description="...")
        resolved: str | None = not_from_web()                      # set by prepare(), never by a request

    def run_my_kind(params: MyParams, ctx: JobContext) -> dict:   # the runner, on a worker
        ctx.progress(0.5, "half way")                              # fraction 0..1 + message (also a log line)
        if ctx.should_stop(): ...                                  # or ctx.check_stop(): raises JobCancelled
        ctx.add_artifact(folder)                                    # a classifier artifact folder in ctx.work_dir
        return {"summary": ...}                                     # the job's result (JSON)

    register_kind(JobKind(
        name="my-kind", title="My kind", description="...", config=MyParams, runner=run_my_kind,
        prepare=None,          # optional: (params, SubmitContext) -> Prepared (resolve ids, pick the queue)
        queue="cpu",
    ))

Parameters are checked when the job is submitted (unknown names, types, ranges), so a bad request is a 422
naming ``params.<name>``, never a failed job; what is stored is the model's JSON (with what prepare() added),
and it is validated again when a worker loads it. A field marked ``not_from_web()`` is accepted only from the
CLI or set by prepare() (e.g. a server-side path): requests from the web name things by id only. A field
marked ``form=False`` (``Field(json_schema_extra={"form": False})``) is left to the form's JSON box.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, Field, ValidationError

from app.models import Role
from app.services.errors import Invalid, NotFound
from policy.configs import Config, one_line

if TYPE_CHECKING:
    from app.core.config import Settings
    from app.core.db import Database
    from app.jobs.context import JobContext

# Parameter types. "project" is a project name, "snapshot" a snapshot id; the kind's prepare() resolves them.
TYPES = ("str", "int", "float", "bool", "choice", "object", "int-list", "float-list", "project", "snapshot",
         "mapping", "int-list-or-bool", "float-list-or-bool", "str-list")


@dataclass(frozen=True)
class Param:
    name: str
    type: str
    default: Any = None
    required: bool = False
    help: str = ""
    choices: tuple[str, ...] = ()
    minimum: float | None = None
    maximum: float | None = None
    nullable: bool = False  # null is a value (e.g. "no limit")
    api: bool = True  # False: only the CLI may set it (server-side paths)
    form: bool = True  # shown as its own field on the new-job form (else only in the JSON box)

    def __post_init__(self) -> None:
        if self.type not in TYPES:
            raise ValueError(f"Param {self.name}: unknown type {self.type!r}")

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "type": self.type, "default": self.default, "required": self.required,
                "help": self.help, "choices": list(self.choices), "minimum": self.minimum, "maximum": self.maximum,
                "nullable": self.nullable, "form": self.form}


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

    params: BaseModel | dict[str, Any]  # a model instance is stored as its JSON
    queue: str = "cpu"
    project_id: int | None = None
    snapshot_id: str | None = None
    notes: list[str] = field(default_factory=list)  # first log lines of the job (e.g. "snapshot created")


Runner = Callable[[Any, "JobContext"], dict[str, Any] | None]
Prepare = Callable[[Any, SubmitContext], Prepared]


def not_from_web(default: Any = None, **kw: Any) -> Any:
    """A field a web request may not set (a server path, or what prepare() resolves); the form never shows it."""
    return Field(default, json_schema_extra={"api": False}, **kw)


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
    params: tuple[Param, ...] = ()
    config: type[Config] | None = None  # the parameters' model (kinds without one still list Params)
    description: str = ""
    prepare: Prepare | None = None
    queue: str = "cpu"  # when prepare() does not choose
    role: Role = Role.researcher  # who may start it from the web
    max_attempts: int | None = None  # None: DASIP_JOB_MAX_ATTEMPTS
    produces_artifacts: bool = False
    form: bool = True  # offered on the new-job form (False: started elsewhere, e.g. imports by the Import page)

    def describe(self) -> dict[str, Any]:
        schema = web_schema(self.config) if self.config is not None else _params_schema(self.params)
        return {"kind": self.name, "title": self.title, "description": self.description, "queue": self.queue,
                "schema": schema, "produces_artifacts": self.produces_artifacts, "form": self.form}

    def load(self, params: Mapping[str, Any]) -> Any:
        """Stored params as the runner takes them: an instance of the model (validated again), else a dict."""
        return self.config.parse(params) if self.config is not None else dict(params)


def _params_schema(params: tuple[Param, ...]) -> dict[str, Any]:
    """A JSON schema for a kind still described by Params (the form reads schemas only)."""
    item = {"int-list": "integer", "float-list": "number", "str-list": "string",
            "int-list-or-bool": "integer", "float-list-or-bool": "number"}
    props: dict[str, Any] = {}
    for p in params:
        if not p.api:
            continue
        if p.type == "choice":
            s: dict[str, Any] = {"enum": list(p.choices)}
        elif p.type in item:
            s = {"type": "array", "items": {"type": item[p.type]}}
            if p.type.endswith("-or-bool"):
                s = {"anyOf": [s, {"type": "boolean"}]}
        elif p.type == "mapping":
            s = {"anyOf": [{"enum": ["paper", "paper-3level"]}, {"type": "object"}]}
        else:
            s = {"type": {"int": "integer", "float": "number", "bool": "boolean", "object": "object"}.get(p.type,
                                                                                                          "string")}
        if p.minimum is not None:
            s["minimum"] = p.minimum
        if p.maximum is not None:
            s["maximum"] = p.maximum
        if p.nullable:
            s = {"anyOf": [s, {"type": "null"}]}
        props[p.name] = {**s, "default": p.default, "description": p.help, **({} if p.form else {"form": False})}
    return {"type": "object", "properties": props, "required": [p.name for p in params if p.required and p.api]}


_KINDS: dict[str, JobKind] = {}
_lock = threading.Lock()
_load_lock = threading.Lock()
_loaded = False


def register_kind(kind: JobKind, *, replace: bool = False) -> JobKind:
    """Add a kind to the registry (a second kind of the same name is an error unless replace=True)."""
    with _lock:
        if kind.name in _KINDS and not replace and _KINDS[kind.name] is not kind:
            raise ValueError(f"job kind {kind.name!r} is registered already")
        _KINDS[kind.name] = kind
    return kind


def _load_builtin() -> None:
    global _loaded
    if _loaded:
        return
    with _load_lock:  # two job threads asking at once must both see the whole registry
        if not _loaded:
            import app.jobs.kinds  # noqa: F401  (registers the built-in kinds)

            _loaded = True


def get_kind(name: str) -> JobKind:
    _load_builtin()
    kind = _KINDS.get(name)
    if kind is None:
        raise NotFound(f"no job kind {name!r} (known: {', '.join(sorted(_KINDS))})")
    return kind


def all_kinds() -> list[JobKind]:
    _load_builtin()
    return [_KINDS[k] for k in sorted(_KINDS)]


# ------------------------------------------------------------------------------------------- validation


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (isinstance(v, int | float) and not isinstance(v, bool)) and math.isfinite(float(v))


def _range(p: Param, v: float, where: str) -> None:
    if p.minimum is not None and v < p.minimum:
        raise Invalid(f"{where}: must be at least {p.minimum:g}, got {v!r}")
    if p.maximum is not None and v > p.maximum:
        raise Invalid(f"{where}: must be at most {p.maximum:g}, got {v!r}")


def check_value(p: Param, value: Any, where: str) -> Any:
    """One parameter's value, checked and normalised (ints stay ints, floats become floats)."""
    if value is None:
        if p.nullable or not p.required:
            return None
        raise Invalid(f"{where}: is required")
    t = p.type
    if t in ("str", "project", "snapshot"):
        if not isinstance(value, str) or not value.strip():
            raise Invalid(f"{where}: must be a non-empty string, got {value!r}")
        if len(value) > 500:
            raise Invalid(f"{where}: is longer than 500 characters")
        return value.strip()
    if t == "choice":
        if value not in p.choices:
            raise Invalid(f"{where}: must be one of {', '.join(p.choices)}, got {value!r}")
        return value
    if t == "int":
        if not _is_int(value):
            raise Invalid(f"{where}: must be an integer, got {value!r}")
        _range(p, value, where)
        return int(value)
    if t == "float":
        if not _is_number(value):
            raise Invalid(f"{where}: must be a number, got {value!r}")
        _range(p, float(value), where)
        return float(value)
    if t == "bool":
        if not isinstance(value, bool):
            raise Invalid(f"{where}: must be true or false, got {value!r}")
        return value
    if t == "object":
        if not isinstance(value, Mapping):
            raise Invalid(f"{where}: must be an object, got {value!r}")
        return dict(value)
    if t == "mapping":  # a preset name or an object label -> triple string (checked by the kind)
        if isinstance(value, str | Mapping):
            return value if isinstance(value, str) else dict(value)
        raise Invalid(f"{where}: must be a preset name or an object of label -> triple, got {value!r}")
    if t == "str-list":  # ids (artifacts, datasets): each a non-empty string
        if not isinstance(value, list | tuple) or len(value) > 100:
            raise Invalid(f"{where}: must be a list of strings, got {value!r}")
        items = []
        for i, item in enumerate(value):
            if not isinstance(item, str) or not item.strip() or len(item) > 500:
                raise Invalid(f"{where}[{i}]: must be a non-empty string, got {item!r}")
            items.append(item.strip())
        return items
    if t in ("int-list-or-bool", "float-list-or-bool") and isinstance(value, bool):
        return value
    if t in ("int-list", "float-list", "int-list-or-bool", "float-list-or-bool"):
        ints = t.startswith("int")
        if not isinstance(value, list | tuple) or len(value) > 100:
            raise Invalid(f"{where}: must be a list of {'integers' if ints else 'numbers'}"
                          f"{' or true/false' if t.endswith('bool') else ''}, got {value!r}")
        out = []
        for i, item in enumerate(value):
            if not (_is_int(item) if ints else _is_number(item)):
                raise Invalid(f"{where}[{i}]: must be {'an integer' if ints else 'a number'}, got {item!r}")
            _range(p, float(item), f"{where}[{i}]")
            out.append(int(item) if ints else float(item))
        return out
    raise AssertionError(t)  # pragma: no cover - Param checks the type


def parse_mapping_param(value: Any, where: str = "params.mapping") -> tuple[dict[str, Any], str | None]:
    """A "mapping" parameter's value (preset name or label -> triple) as parsed triples and the preset's name
    (None for an object); the kind checks it against its labels. Imports policy lazily (submission stays light)."""
    from policy.triple import MAPPING_PRESETS, TripleError, parse_mapping

    preset = None
    if isinstance(value, str):
        if value not in MAPPING_PRESETS:
            raise Invalid(f"{where}: unknown preset {value!r} (choose from {', '.join(MAPPING_PRESETS)})")
        preset, value = value, MAPPING_PRESETS[value]
    try:
        return parse_mapping(value), preset
    except TripleError as exc:
        raise Invalid(f"{where}: {exc}") from None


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


def check_params(kind: JobKind, raw: Any, via: str = "api") -> Any:
    """The kind's parameters from a request: unknown names refused, defaults filled, values checked (an
    instance of the kind's model; a dict for a kind still described by Params)."""
    if raw is None:
        raw = {}
    if not isinstance(raw, Mapping):
        raise Invalid("params: must be an object")
    if kind.config is not None:
        return _check_config(kind, kind.config, raw, via)
    allowed = {p.name: p for p in kind.params if p.api or via != "api"}
    unknown = sorted(set(raw) - set(allowed))
    if unknown:
        hidden = [u for u in unknown if any(p.name == u for p in kind.params)]
        if hidden:
            raise Invalid(f"params.{hidden[0]}: cannot be set through the web API (use the CLI on the server)")
        raise Invalid(f"params: unknown parameter(s) {', '.join(unknown)} for {kind.name} "
                      f"(known: {', '.join(sorted(allowed))})")
    out: dict[str, Any] = {}
    for name, p in allowed.items():
        if name in raw:
            out[name] = check_value(p, raw[name], f"params.{name}")
        elif p.required:
            raise Invalid(f"params.{name}: is required")
        else:
            out[name] = p.default
    return out
