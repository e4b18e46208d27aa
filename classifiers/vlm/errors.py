"""Errors of the VLM classifiers: one class per kind of problem, each message names the file or field."""

from __future__ import annotations


class VLMError(Exception):
    """A missing or incompatible model folder, bad training input or a bad artifact for the VLM classifiers."""


class EndpointError(VLMError):
    """The chat endpoint could not be reached, answered with an HTTP error or sent something that is not a label."""


class Cancelled(Exception):
    """Raised when ``should_stop()`` asked a training run to stop; nothing was written at ``out``."""
