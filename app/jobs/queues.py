"""The two huey queues (cpu, gpu) that carry "run job N" messages to workers.

Storage follows DASIP_QUEUE_URL (Settings.queue_url): ``sqlite:///PATH`` (default: queue.db in the data dir) is
huey's SqliteHuey, ``redis://HOST:PORT/DB`` (or rediss://) its RedisHuey, so workers on other machines share one
queue. Each queue is its own huey instance named ``<DASIP_QUEUE_NAME>-cpu`` / ``-gpu``.

huey delivers a message at most once (FACTS.md): a message only says "job N may run now". Everything else (who
runs it, whether it already ran, what happens when a worker dies) is decided in the app database, so a lost or
duplicated message is harmless: see app.jobs.service (claim) and app.jobs.worker (reaper).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from huey import Huey, RedisHuey, SqliteHuey

from app.core.config import Settings
from app.jobs.config import job_config

QUEUES: tuple[str, ...] = ("cpu", "gpu")
TASK_NAME = "run_job"


class QueueConfigError(ValueError):
    """DASIP_QUEUE_URL names a storage huey cannot use; the message says which and why."""


# The task body: set by the worker module (it needs the worker's identity, which huey does not carry).
_runner: Callable[[int], Any] | None = None
_instances: dict[tuple[str, str], Huey] = {}
_wrappers: dict[int, Any] = {}  # id(huey) -> its run_job TaskWrapper
_lock = threading.Lock()


def set_runner(fn: Callable[[int], Any]) -> None:
    global _runner
    _runner = fn


def _run_job(job_id: int) -> None:
    if _runner is None:  # a consumer that is not app.jobs.worker picked the message up
        raise RuntimeError("dasip job messages are executed by `dasip worker`, not by huey_consumer")
    _runner(int(job_id))


def _build(url: str, name: str) -> Huey:
    if url.startswith(("redis://", "rediss://", "unix://")):
        h: Huey = RedisHuey(name, url=url, results=False, utc=True)
    elif url.startswith("sqlite:///"):
        path = Path(url.removeprefix("sqlite:///"))
        path.parent.mkdir(parents=True, exist_ok=True)
        h = SqliteHuey(name, filename=str(path), results=False, utc=True, timeout=10)
    else:
        raise QueueConfigError(
            f"DASIP_QUEUE_URL: {url!r} is not a queue huey can use (sqlite:///PATH or redis://HOST:PORT/DB)"
        )
    _wrappers[id(h)] = h.task(name=TASK_NAME)(_run_job)
    return h


def get_queue(settings: Settings, queue: str) -> Huey:
    """The huey instance of one queue (process-wide, one per URL and name)."""
    if queue not in QUEUES:
        raise QueueConfigError(f"unknown queue {queue!r} (choose from {', '.join(QUEUES)})")
    name = f"{job_config(settings).queue_name}-{queue}"
    key = (settings.queue_url, name)
    with _lock:
        h = _instances.get(key)
        if h is None:
            h = _instances[key] = _build(settings.queue_url, name)
        return h


def enqueue(settings: Settings, queue: str, job_id: int) -> None:
    """Put one "run job N" message on the queue."""
    h = get_queue(settings, queue)
    h.enqueue(_wrappers[id(h)].s(int(job_id)))


def pending_job_ids(settings: Settings, queue: str) -> set[int]:
    """Job ids of the messages waiting in the queue (read without taking them)."""
    h = get_queue(settings, queue)
    out: set[int] = set()
    for task in h.pending():
        if task.args:
            out.add(int(task.args[0]))
    return out


def queue_sizes(settings: Settings) -> dict[str, int]:
    return {q: int(get_queue(settings, q).pending_count()) for q in QUEUES}


def forget_queues() -> None:
    """Tests point apps at new queue files: drop the cached instances (and their connections)."""
    with _lock:
        for h in _instances.values():
            with contextlib.suppress(Exception):  # closing is best effort
                h.storage.close()
        _instances.clear()
        _wrappers.clear()
