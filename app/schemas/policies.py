"""The policy registry: SIP checkpoints (with their configuration) and the episode stores that can train one."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from app.schemas.common import Public


class PolicyConfig(Public):
    """The checkpoint's config.json, the fields a list shows (null where the config lacks one)."""

    task: str | None = None
    obs_type: str | None = None
    interpolant: str | None = None
    target: str | None = None
    state_dim: int | None = None
    action_dim: int | None = None
    down_dims: list[int] | None = None
    image_size: int | None = None
    horizon: int | None = None
    n_obs_steps: int | None = None
    n_action_steps: int | None = None


class PolicyPublic(Public):
    id: str = Field(description="pol-... (registered) or repo-... (the repo's checkpoints/)")
    name: str
    source: str | None = Field(description="train, import or repo")
    job_id: int | None
    created_at: str | None
    config: PolicyConfig | None
    read_only: bool
    train: dict[str, Any] | None = Field(None, description="the training run's summary (trained checkpoints)")


class PolicyDetail(PolicyPublic):
    files: list[str]
    has_loss_png: bool
    config_full: dict[str, Any] | None = Field(description="config.json as written (null if unreadable)")
    error: str | None = None


class TrainingStore(Public):
    """An episode store of the data dir's datasets/."""

    name: str
    project: str | None = Field(description="the project it was imported into, if any")
    env: str | None
    episodes: int
    steps: int
    trainable: bool = Field(description="it has state and action arrays (a policy can learn from it)")
