"""Errors of the VLM classifiers: one class per kind of problem, each message names the file or field."""

from __future__ import annotations

# one Cancelled for every classifier kind (re-exported here for the VLM modules)
from classifiers.errors import Cancelled


class VLMError(Exception):
    """A missing or incompatible model folder, bad training input or a bad artifact for the VLM classifiers."""


class EndpointError(VLMError):
    """The chat endpoint could not be reached, answered with an HTTP error or sent something that is not a label."""


__all__ = ["Cancelled", "EndpointError", "VLMError"]
