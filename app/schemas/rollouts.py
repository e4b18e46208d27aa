"""The result page's data of a rollout or calibrate job (its view.json, written by the job)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field

from app.schemas.common import Public


class PlotRef(Public):
    """A plot, fetched as /api/rollouts/{job_id}/plots/{its position}.png."""

    title: str
    kind: str = Field(description="scatter (success vs compute) or compute (NFE per control step)")
    mode: str | None
    file: str


class VideoRef(Public):
    """An episode video, fetched as /api/rollouts/{job_id}/videos/{its position}.mp4."""

    mode: str
    title: str
    seed: int
    sample_seed: int
    success: bool
    nfe: float | int
    labels: dict[str, Any]
    file: str


class RolloutView(Public):
    """A rollout's view (`kind` "rollout": every field down to `tables`) or a calibration's (`kind` "calibrate":
    `artifact` and `evidence`). The nested documents are the runtime's results (policy/runtime)."""

    job_id: int
    kind: Literal["rollout", "calibrate"]
    env: str
    policy: str
    downloads: list[str] = Field(description="file names for /api/rollouts/{job_id}/files/{name}")
    plots: list[PlotRef]
    videos: list[VideoRef]
    created_at: str | None = None
    code_version: str | None = None
    checkpoint: Any = None
    classifiers: list[dict[str, Any]] | None = None
    config: dict[str, Any] | None = None
    seeds: dict[str, Any] | None = None
    mapping: dict[str, Any] | None = None
    max_triple: str | None = None
    options: dict[str, Any] | None = None
    torch_threads: int | None = None
    device: str | None = None
    vector: Any = None
    wall_s: float | None = None
    order: list[str] | None = Field(None, description="the modes in the order the page shows them")
    modes: dict[str, dict[str, Any]] | None = None
    summary: Any = None
    episodes: dict[str, list[dict[str, Any]]] | None = Field(None, description="per mode, one row an episode")
    tables: dict[str, Any] | None = None
    artifact: str | None = Field(None, description="calibrate: the classifier artifact calibrated")
    evidence: dict[str, Any] | None = Field(None, description="calibrate: the calibration's evidence")


class FlaggedClassifier(Public):
    """A classifier at or below its majority baseline: never pre-selected."""

    id: str
    name: str
    accuracy: float | None
    baseline_accuracy: float | None
    baseline_label: str | None


class RolloutDefaults(Public):
    """The Rollouts form's starting values for a checkpoint (app.services.rollout_plan.defaults)."""

    policy: str | None
    task: str | None
    episodes: int
    vector: int
    modes: str
    video_episodes: int
    classifiers: list[str]
    mapping: dict[str, str] | None
    max_triple: str | None
    calibration: dict[str, Any] | None = Field(description="where the mapping came from (job or committed file)")
    flagged: list[FlaggedClassifier]
    notes: list[str]


class CostSource(Public):
    value: float
    source: str


class ModeEstimate(Public):
    mode: str
    title: str
    runs: int
    calls_per_episode: float
    nfe_per_call: float
    nfe_source: str
    policy_s: float
    classifier_s: float
    sim_s: float
    video_s: float
    seconds: float


class RolloutEstimate(Public):
    """How long a rollout would take, mode by mode, with the source of every cost."""

    seconds: float
    text: str
    modes: list[ModeEstimate]
    costs: dict[str, CostSource | dict[str, CostSource]]
    formula: str
    note: str
