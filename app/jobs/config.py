"""Timing and naming of the job system, from the environment (documented in docs/jobs.md).

    DASIP_JOB_HEARTBEAT_S   seconds between a worker's heartbeats (default 5)
    DASIP_JOB_STALE_S       a running job whose heartbeat is older than this is lost (default 60)
    DASIP_JOB_MAX_ATTEMPTS  default attempts of a job before a lost worker fails it (default 3)
    DASIP_JOB_POLL_S        longest pause of an idle worker between queue polls (default 1)
    DASIP_QUEUE_NAME        prefix of the huey queue names (default "dasip": queues dasip-cpu, dasip-gpu)

Settings.extra may override each (keys job_heartbeat_s, job_stale_s, job_max_attempts, job_poll_s, queue_name),
which is how tests give one app its own short timings without touching the process environment.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from app.core.config import Settings


class JobConfigError(ValueError):
    """A job setting in the environment that cannot be used; the message names the variable."""


@dataclass(frozen=True)
class JobConfig:
    heartbeat_s: float = 5.0
    stale_s: float = 60.0
    max_attempts: int = 3
    poll_s: float = 1.0
    queue_name: str = "dasip"

    @property
    def cancel_check_s(self) -> float:
        # should_stop() reads the DB flag at most this often: cheap, and cancel still lands within seconds
        return min(1.0, self.heartbeat_s)


def _value(settings: Settings, key: str, env: str, default: str) -> str:
    extra = getattr(settings, "extra", None) or {}
    if key in extra:
        return str(extra[key])
    value = os.environ.get(env, "")
    return value if value else default


def job_config(settings: Settings) -> JobConfig:
    def number(key: str, env: str, default: float, low: float) -> float:
        raw = _value(settings, key, env, str(default))
        try:
            value = float(raw)
        except ValueError:
            raise JobConfigError(f"{env}: {raw!r} is not a number") from None
        if value < low:
            raise JobConfigError(f"{env}: must be at least {low}, got {value}")
        return value

    heartbeat = number("job_heartbeat_s", "DASIP_JOB_HEARTBEAT_S", 5.0, 0.1)
    stale = number("job_stale_s", "DASIP_JOB_STALE_S", 60.0, 0.5)
    if stale <= heartbeat:
        raise JobConfigError(f"DASIP_JOB_STALE_S ({stale}) must be longer than DASIP_JOB_HEARTBEAT_S ({heartbeat})")
    name = _value(settings, "queue_name", "DASIP_QUEUE_NAME", "dasip")
    if not name.replace("-", "").replace("_", "").isalnum():
        raise JobConfigError(f"DASIP_QUEUE_NAME: use letters, digits, '-' and '_', got {name!r}")
    return JobConfig(
        heartbeat_s=heartbeat,
        stale_s=stale,
        max_attempts=int(number("job_max_attempts", "DASIP_JOB_MAX_ATTEMPTS", 3, 1)),
        poll_s=number("job_poll_s", "DASIP_JOB_POLL_S", 1.0, 0.05),
        queue_name=name,
    )
