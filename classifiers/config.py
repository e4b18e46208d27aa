"""The base of the trainers' parameter models (classifiers.params.TrainParams, classifiers.vlm.params.LoraParams).

A strict, frozen pydantic model: an integer is an int (not a bool or a string), a flag a bool, an unknown name
is refused. A bad value raises the model's `error` (TrainingError, VLMError) as one line naming the field,
``params.epochs: input should be greater than or equal to 1, got 0``. The modules that declare parameters
import no torch: the app validates a job's parameters with them in its web process. (policy has its own base,
policy.configs.Config: the two libraries share no code; the app's job models extend both.)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Annotated, Any, ClassVar, Self

from pydantic import BaseModel, BeforeValidator, ConfigDict, ValidationError, WithJsonSchema


def first_error(exc: ValidationError, prefix: str) -> str:
    """``PREFIXfield: message`` for the first error, and how many more there are."""
    errors = exc.errors(include_url=False)
    err = errors[0]
    where = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in err["loc"]).lstrip(".")
    cause = (err.get("ctx") or {}).get("error")
    if isinstance(cause, Exception):  # a validator's own message
        text = str(cause)
    else:
        text = f"{err['msg'][:1].lower()}{err['msg'][1:]}, got {err['input']!r}"
    head = f"{prefix}{where}: {text}" if where else f"{prefix.rstrip('.')}: {text}"
    return head + (f" (and {len(errors) - 1} more)" if len(errors) > 1 else "")


class Params(BaseModel):
    """Parameters of one trainer: made from keyword arguments or `from_mapping`; a bad one raises `error`."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)
    error: ClassVar[type[Exception]] = ValueError

    def __init__(self, /, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise self.error(first_error(exc, "params.")) from None

    # model_validate keeps pydantic's structured errors (the app places them itself): it must not go through
    # __init__; only a direct construction gets the one-line error
    __init__.__pydantic_base_init__ = True  # type: ignore[attr-defined]

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | Self | None = None, **overrides: Any) -> Self:
        """Parameters from a mapping of fields (or an instance, whose fields are kept) and keyword overrides."""
        if isinstance(data, cls):
            if not overrides:
                return data
            data = data.model_dump()
        if data is not None and not isinstance(data, Mapping):
            raise cls.error(f"params: expected an object of training parameters, got {type(data).__name__}")
        given = {**dict(data or {}), **overrides}
        unknown = sorted(set(given) - set(cls.model_fields))
        if unknown:
            raise cls.error(f"params: unknown parameter(s) {unknown} (known: {', '.join(cls.model_fields)})")
        try:
            return cls.model_validate(given)
        except ValidationError as exc:
            raise cls.error(first_error(exc, "params.")) from None

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


def study(item: type[int] | type[float], low: float, high: float | None = None,
          paper: Sequence[float] = ()) -> Any:
    """The type of a study option: false or null (skip), true (`paper`, the paper's values) or the values to
    study, each an `item` in [low, high], at most 100; validated to a list, or None for none."""
    what = "an integer" if item is int else "a number"
    bounds = f"from {low:g}" + (f" to {high:g}" if high is not None else "")

    def check(value: Any) -> list[Any] | None:
        if value is True:
            return [item(v) for v in paper]
        if value is False or value is None:
            return None
        if not isinstance(value, list | tuple) or len(value) > 100:
            raise ValueError(f"must be true, false or a list of at most 100 values, got {value!r}")
        for i, v in enumerate(value):
            ok = isinstance(v, int) if item is int else isinstance(v, int | float)
            if isinstance(v, bool) or not ok or v < low or (high is not None and v > high):
                raise ValueError(f"item {i}: must be {what} {bounds}, got {v!r}")
        return [item(v) for v in value]

    items: dict[str, Any] = {"type": "integer" if item is int else "number", "minimum": low}
    if high is not None:
        items["maximum"] = high
    schema = {"anyOf": [{"type": "array", "items": items, "maxItems": 100}, {"type": "boolean"}, {"type": "null"}]}
    return Annotated[list[item] | None, BeforeValidator(check), WithJsonSchema(schema)]  # type: ignore[valid-type]
