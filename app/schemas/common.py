"""Shared pieces of the response models: the base class, the error body, the declared error statuses, files."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field
from starlette.responses import JSONResponse


class Public(BaseModel):
    """Base of every response model: an answer holds exactly the declared keys."""

    model_config = ConfigDict(extra="forbid")


class ErrorOut(Public):
    """The body of every error answer (4xx and 5xx)."""

    detail: str = Field(description="what went wrong, for a person to read")


class Ok(Public):
    """An action that has nothing else to say."""

    ok: bool = True


def as_declared(payload: dict[str, Any]) -> JSONResponse:
    """A hot route's answer (next, vote), sent as the service built it. FastAPI would validate it against the
    route's response model again and encode it twice; these payloads are built key by key to that model (the
    schemathesis fuzz checks every answer against the OpenAPI schema), and the labelling loop pays for each
    step on every request."""
    return JSONResponse(payload)


# Times leave the services as ISO 8601 text (UTC); they are declared as text so they are sent unchanged.
Timestamp = Annotated[str, Field(description="ISO 8601 time, UTC")]

_WHY = {
    400: "malformed request (the message says what to send)",
    401: "not logged in: no session, or an invalid or revoked API token",
    403: "not allowed: the account lacks the role, or a cookie write lacks its X-CSRF-Token",
    404: "no such object (a malformed id names nothing either)",
    409: "conflicts with the object's state (the message says which)",
    413: "the body is over its size limit",
    415: "an upload of a type the importers do not read",
    422: "a wrong value (the message names the field)",
    429: "too many attempts: wait Retry-After seconds",
    503: "a service it needs (the job queue) is unreachable",
}

SERVER_ERRORS: dict[int | str, dict[str, Any]] = {
    "5XX": {"model": ErrorOut, "description": "a server error (logged on the server)"},
}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """`responses=` entries for the statuses a route can refuse with, each with the `ErrorOut` body."""
    return {code: {"model": ErrorOut, "description": _WHY[code]} for code in codes}


def file_response(*media_types: str, description: str = "the file") -> dict[int | str, dict[str, Any]]:
    """`responses=` entry for a route that answers a file (its 200 has no JSON model)."""
    binary = {"schema": {"type": "string", "format": "binary"}}
    return {200: {"description": description, "content": {m: binary for m in media_types}}}
