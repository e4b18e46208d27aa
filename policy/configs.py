"""The base of every run configuration (a rollout, a calibration, a training): a strict pydantic model whose
errors are one line naming the field.

A configuration is validated when it is made, from keyword arguments or a mapping (`Config.parse`); a bad
value raises the model's `error` (a `ConfigError`) with a message such as ``episodes: must be at least 1,
got 0`` or ``grid[2]: bad triple '7:nope:ode' ...``. The app prefixes ``params.`` for a job's 422, the CLI
prints it as one line. Strict: an integer is an int (not a bool, a float or a string), a flag a bool.

A check that involves several fields raises `FieldError(field, message)` from a model validator, so the
message still names the field it is about.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, Self

from pydantic import BaseModel, ConfigDict, ValidationError


class ConfigError(ValueError):
    """A configuration that cannot run: one line, starting with the field it is about."""


class FieldError(ValueError):
    """A cross-field check's failure, located at `field` (raised inside a model validator)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def _where(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _num(x: Any) -> str:
    return f"{x:g}" if isinstance(x, int | float) and not isinstance(x, bool) else str(x)


_MESSAGES: dict[str, str] = {
    "int_type": "must be an integer, got {input!r}",
    "int_parsing": "must be an integer, got {input!r}",
    "int_from_float": "must be an integer, got {input!r}",
    "float_type": "must be a number, got {input!r}",
    "float_parsing": "must be a number, got {input!r}",
    "finite_number": "must be a finite number, got {input!r}",
    "bool_type": "must be true or false, got {input!r}",
    "bool_parsing": "must be true or false, got {input!r}",
    "string_type": "must be a string, got {input!r}",
    "string_too_short": "must be a non-empty string",
    "string_too_long": "is longer than {max_length} characters",
    "string_pattern_mismatch": "{input!r} does not have the expected form",
    "greater_than_equal": "must be at least {ge}, got {input!r}",
    "greater_than": "must be greater than {gt}, got {input!r}",
    "less_than_equal": "must be at most {le}, got {input!r}",
    "less_than": "must be less than {lt}, got {input!r}",
    "literal_error": "must be one of {expected}, got {input!r}",
    "list_type": "must be a list, got {input!r}",
    "too_short": "give at least {min_length}",
    "too_long": "give at most {max_length} items",
    "dict_type": "must be an object, got {input!r}",
    "missing": "is required",
    "extra_forbidden": "is not a setting here",
}


def error_lines(exc: ValidationError) -> list[tuple[str, str]]:
    """(field path, message) per error: ``("grid[0]", "bad triple ...")``; the path is "" for the whole object."""
    out = []
    for err in exc.errors(include_url=False):
        ctx = dict(err.get("ctx") or {})
        cause = ctx.get("error")
        loc = tuple(err.get("loc") or ())
        if isinstance(cause, FieldError):
            loc = (cause.field,)
        if isinstance(cause, Exception):
            message = str(cause)
        else:
            template = _MESSAGES.get(err["type"])
            values = {k: _num(v) for k, v in ctx.items()}
            message = template.format(input=err.get("input"), **values) if template else err["msg"]
        out.append((_where(loc), message))
    return out


def one_line(exc: ValidationError, prefix: str = "") -> str:
    """The first error as ``PREFIXfield: message`` (``PREFIX: message`` for the object); how many more, if any."""
    lines = error_lines(exc)
    where, message = lines[0]
    head = f"{prefix}{where}: {message}" if where else f"{prefix.rstrip('.') or 'config'}: {message}"
    return head + (f" (and {len(lines) - 1} more)" if len(lines) > 1 else "")


class Config(BaseModel):
    """A run configuration: made from keyword arguments or `parse(mapping)`; a bad one raises `error`."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)
    error: ClassVar[type[ConfigError]] = ConfigError

    def __init__(self, /, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise self.error(one_line(exc)) from None

    # validation (model_validate) must not go through __init__: it keeps the structured errors that callers
    # such as the job registry place themselves; only a direct construction gets the one-line error
    __init__.__pydantic_base_init__ = True  # type: ignore[attr-defined]

    @classmethod
    def parse(cls, data: Mapping[str, Any] | Self) -> Self:
        """`data` checked (an instance of this model is returned as it is)."""
        if isinstance(data, cls):
            return data
        if not isinstance(data, Mapping):
            raise cls.error(f"{cls.__name__}: expected an object of settings, got {type(data).__name__}")
        try:
            return cls.model_validate(dict(data))
        except ValidationError as exc:
            raise cls.error(one_line(exc)) from None

    @classmethod
    def field_names(cls) -> set[str]:
        """Every name a field may be given by: its own and its aliases (a renamed setting's old name)."""
        names = set(cls.model_fields)
        for info in cls.model_fields.values():
            alias = info.validation_alias
            choices = getattr(alias, "choices", None)
            if isinstance(alias, str):
                names.add(alias)
            elif choices:
                names.update(c for c in choices if isinstance(c, str))
        return names
