"""Errors shared by every classifier kind (CNN, ResNet-18, few-shot and LoRA VLM)."""

from __future__ import annotations


class Cancelled(Exception):
    """``should_stop()`` answered True during training, a build or an evaluation; nothing was written at
    ``out`` (a training run's checkpoint stays, so a later run resumes from it)."""


__all__ = ["Cancelled"]
