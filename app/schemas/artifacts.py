"""The artifact registry: classifier artifacts with their metrics summary, and one artifact with its manifest."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from app.schemas.common import Public, Timestamp


class StudyPoint(Public):
    """One row of a study: accuracy by training images, by noise sigma or by shots."""

    train_images: int | None = None
    sigma: float | None = None
    shots: int | None = None
    accuracy: float | None = None


class MetricsSummary(Public):
    """The numbers the registry compares side by side (any kind's held-out split). Every key may be missing
    from a row written by an older version."""

    split: str | None = None
    n: int | None = None
    accuracy: float | None = None
    macro_f1: float | None = None
    baseline_accuracy: float | None = None
    baseline_label: str | None = None
    latency_median_ms: float | None = None
    latency_p95_ms: float | None = None
    train_seconds: float | None = None
    epochs_run: int | None = None
    val_accuracy: float | None = None
    train_accuracy: float | None = None
    data_efficiency: list[StudyPoint] | None = None
    noise_robustness: list[StudyPoint] | None = None
    shots_study: list[StudyPoint] | None = None
    committee: int | None = Field(None, description="networks of its committee (query by committee), when it has one")


class ArtifactPublic(Public):
    id: str
    kind: str = Field(description="cnn, resnet18, fewshot-vlm, lora-vlm")
    name: str
    project: str | None
    snapshot_id: str | None
    snapshot_hash: str | None
    env: str | None
    classes: list[str]
    metrics: MetricsSummary
    mapping_version: int
    size_bytes: int
    job_id: int | None
    created_at: Timestamp | None
    beats_baseline: bool | None = Field(None, description="held-out accuracy above the majority baseline (null: "
                                        "not measured); a classifier that does not is never pre-selected")


class JobRef(Public):
    id: int
    kind: str
    status: str


class ArtifactDetail(ArtifactPublic):
    """The registry row plus its manifest; a damaged artifact has `damaged` true and `error` instead."""

    damaged: bool
    error: str | None = None
    format_version: int | None = None
    mapping: dict[str, str] | None = Field(None, description="label -> triple")
    preprocessing: dict[str, Any] | None = None
    metrics_full: dict[str, Any] | None = None
    params: dict[str, Any] | None = None
    snapshot: dict[str, Any] | None = None
    code_version: str | None = None
    manifest_created_at: str | None = None
    files: list[str] | None = None
    has_confusion_png: bool | None = None
    job: JobRef | None = None
