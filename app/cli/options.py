"""Command-line options generated from a run's configuration model (policy.configs.Config).

    @root.command("rollout")
    @config_options(RolloutConfig, names={"confidence_threshold": ("--confidence",)})
    def rollout_command(settings: RolloutConfig, ckpt: Path = typer.Option(...), ...) -> None: ...

Every field becomes `--field-name` (plus the old names given in `names`; a flag is `--name/--no-name`, or the
pair given), with the field's description, default and bounds; `--config FILE.json` reads settings from a
file (a JSON object of settings, or a rollout result, whose `config` is used), and the options given on the
command line override it. The command receives the validated model as `settings`, so adding a field to the
model adds its option. A bad value is one line naming the option (CliError), before anything is loaded.
"""

from __future__ import annotations

import functools
import inspect
import json
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal

import annotated_types
import typer
from pydantic import ValidationError
from pydantic.fields import FieldInfo

from app.cli.groups import CliError
from policy.configs import Config, error_lines

Parser = Callable[[str, str], Any]  # (text, option label) -> value for the model
RUN_GIVEN = ("ckpt", "classifiers", "video_dir")  # what a stored rollout config records besides the settings


def _bare(annotation: Any) -> Any:
    """`int | None` -> int (the option is optional anyway: not given means the model's default)."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        annotation = args[0] if len(args) == 1 else str
    if typing.get_origin(annotation) is typing.Annotated:
        annotation = typing.get_args(annotation)[0]
    return annotation


def _ints(text: str, label: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise CliError(f"{label} {text!r}: expected comma-separated integers") from None


def _floats(text: str, label: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise CliError(f"{label} {text!r}: expected comma-separated numbers") from None


def _strs(text: str, label: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def _json_or_text(text: str, label: str) -> Any:
    """An object option: a JSON file, inline JSON, or the text as it is (which the model may parse)."""
    path = Path(text)
    if path.is_file():
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise CliError(f"{label} {path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    if text.lstrip().startswith("{"):
        try:
            return json.loads(text)
        except json.JSONDecodeError as exc:
            raise CliError(f"{label}: not valid JSON ({exc.msg})") from None
    return text


def _kind(info: FieldInfo) -> tuple[type, Parser | None]:
    """The option's click type and the parser from its text (None: click converts it)."""
    ann = _bare(info.annotation)
    origin = typing.get_origin(ann)
    if origin is list:
        (item,) = typing.get_args(ann) or (str,)
        return str, _ints if _bare(item) is int else _strs
    if origin is tuple:
        return str, _floats
    if origin is dict:
        return str, _json_or_text
    if ann in (int, float, bool):
        return ann, None
    return str, None


def _bounds(info: FieldInfo) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for m in info.metadata:
        if isinstance(m, annotated_types.Ge):
            out["min"] = m.ge
        elif isinstance(m, annotated_types.Le):
            out["max"] = m.le
    return out


def _help(info: FieldInfo) -> str:
    text = info.description or ""
    choices = typing.get_args(_bare(info.annotation)) if typing.get_origin(_bare(info.annotation)) is Literal else ()
    if choices:
        text += f"; one of {', '.join(choices)}"
    if info.default not in (None, {}, []) and not info.is_required() and not isinstance(info.default, bool):
        default = ",".join(map(str, info.default)) if isinstance(info.default, list | tuple) else info.default
        text += f" (default: {default})"  # not [..]: rich would take it for markup
    return text


def read_config_file(path: Path, model: type[Config]) -> dict[str, Any]:
    """Settings from --config: a JSON object of settings, or a rollout result (its `config`, without what
    the run was given: checkpoint folder, classifier names, video folder)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise CliError(f"--config {path}: cannot be read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise CliError(f"--config {path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    if isinstance(data, dict) and data.get("format") == "dasip-rollouts" and isinstance(data.get("config"), dict):
        data = {k: v for k, v in data["config"].items() if k not in RUN_GIVEN}
    if not isinstance(data, dict):
        raise CliError(f"--config {path}: expected a JSON object of settings")
    unknown = sorted(set(data) - model.field_names())
    if unknown:
        raise CliError(f"--config {path}: unknown setting(s) {', '.join(unknown)}")
    return data


def config_options(model: type[Config], *, names: Mapping[str, tuple[str, ...]] | None = None,
                   flags: Mapping[str, str] | None = None, parsers: Mapping[str, Parser] | None = None,
                   sugar: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
                   ) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorate a command whose first parameter is `settings: <model>`: one option per field of `model`.

    `names`: more option names of a field (its old ones); `flags`: the `--x/--no-y` pair of a bool field;
    `parsers`: field -> parser of its text; `sugar(given, options)`: turns the command's own options
    (e.g. `--seeds START:COUNT`) into fields of `given` before validation.
    """
    names, flags, parsers = dict(names or {}), dict(flags or {}), dict(parsers or {})

    def decorate(fn: Callable[..., Any]) -> Callable[..., Any]:
        hints = typing.get_type_hints(fn, include_extras=True)  # the command's own options, resolved for typer
        own = [p.replace(annotation=hints.get(p.name, p.annotation))
               for p in inspect.signature(fn).parameters.values() if p.name != "settings"]
        taken = {p.name for p in own}
        fields: dict[str, tuple[str, Parser | None]] = {}  # field -> (option label, parser)
        generated = []
        for field, info in model.model_fields.items():
            if field in taken:
                raise TypeError(f"{fn.__name__}: option {field!r} is both the command's and a field of {model}")
            click_type, parser = _kind(info)
            decls = [f"--{field.replace('_', '-')}", *names.get(field, ())]
            if click_type is bool:
                decls = [flags.get(field, f"--{field.replace('_', '-')}/--no-{field.replace('_', '-')}")]
            label = "/".join(d.split("/")[0] for d in decls)
            fields[field] = (label, parsers.get(field, parser))
            option = typer.Option(None, *decls, help=_help(info), show_default=False,
                                  **(_bounds(info) if click_type in (int, float) else {}))
            generated.append(inspect.Parameter(field, inspect.Parameter.KEYWORD_ONLY, default=option,
                                               annotation=click_type | None))
        config_param = inspect.Parameter(
            "config", inspect.Parameter.KEYWORD_ONLY, annotation=Path | None,
            default=typer.Option(None, "--config", help="JSON file of settings (or a result JSON: its config); "
                                                        "options given here override it."))
        labels = {field: label for field, (label, _) in fields.items()}

        @functools.wraps(fn)
        def command(**kwargs: Any) -> Any:
            given: dict[str, Any] = read_config_file(kwargs["config"], model) if kwargs["config"] else {}
            for field, (label, parser) in fields.items():
                value = kwargs.pop(field)
                if value is not None:
                    given[field] = parser(value, label) if parser is not None and isinstance(value, str) else value
            kwargs.pop("config")
            if sugar is not None:
                sugar(given, kwargs)
            try:
                settings = model.model_validate(given)
            except ValidationError as exc:
                raise CliError(cli_message(error_lines(exc)[0], labels)) from None
            return fn(settings, **kwargs)

        command.__signature__ = inspect.Signature([*own, *generated, config_param])  # type: ignore[attr-defined]
        command.__annotations__ = {}  # typer reads the signature's annotations
        command.option_labels = labels  # type: ignore[attr-defined]
        return command

    return decorate


def cli_message(line: tuple[str, str] | str, labels: Mapping[str, str]) -> str:
    """A configuration error with its field named as the option: 'episodes: ...' -> '--episodes: ...'."""
    if isinstance(line, str):
        where, sep, message = line.partition(": ")
        if not sep:
            return line
    else:
        where, message = line
    field = where.split("[", 1)[0].split(".", 1)[0]
    if field in labels:
        where = labels[field] + where[len(field):]
    return f"{where}: {message}" if where else message
