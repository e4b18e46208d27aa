"""Shards: child jobs of a rollout or calibrate job, run by any worker, waited for by their parent.

A sharded job (params ``shards`` > 1) hands each batch of shard runs to ``run_children``:

- **create**: one child job per shard (kind ``rollout-shard`` / ``calibrate-shard``, the parent's queue), in one
  transaction, each marked with ``parent_id`` and a ``shard_key`` unique among the parent's children. A child
  that already exists under that key (a requeued parent's earlier attempt made it) is reused: a finished one
  is not run again, a running one is waited for. Their messages go on the queue, so any free worker takes them.
- **wait without blocking a slot**: while it waits, the parent claims its own children that are still
  queued and runs them in its own thread (``JobContext.run_inline``, the executor's claim-run-publish path).
  So with one worker the parent runs every shard itself, one after the other (no deadlock: a parent only
  ever waits for children that are *running* on another worker, and a child never waits for anything);
  with more workers the others take the remaining messages at the same time.
- **a dead worker**: its running child stops heartbeating; the reaper requeues it (max_attempts as for any
  job) and the parent or another worker runs it again. The other children's results are kept. A parent that
  dies is requeued too; its next attempt finds its children by key and keeps the finished ones.
- **cancel**: cancelling the parent cancels its unfinished children in the same transaction
  (app.jobs.service.cancel_job); a child that fails or is cancelled on its own fails the parent, which then
  cancels the rest. A graceful worker stop hands the parent back to the queue and leaves the children be.

A child's output (a rollout result, a calibration shard's episodes) is a JSON file in the parent's checkpoint
folder (``jobs/<parent>/checkpoint/shards/<key>.json``, on the shared data dir), written before the child
succeeds; the child's own result names it. The folder goes when the parent finishes.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlmodel import Session, col, select

from app.core.files import write_json_atomic
from app.jobs import queues, service
from app.jobs.context import JobCancelled, JobContext
from app.models import Job, JobStatus, utcnow
from app.models.job import FINISHED

POLL_S = 0.5  # the parent's look at its children while none is left for it to run


class ShardFailed(Exception):
    """A shard failed (or was cancelled) on its own: the sharded run cannot be pooled; the message says which."""


@dataclass(frozen=True)
class ChildSpec:
    key: str  # unique among the parent's children (<= 64 characters)
    params: dict[str, Any]  # the child kind's params (its model's JSON)
    units: int = 1  # its share of the work, for the parent's progress bar


def shard_file(ctx_or_dir: JobContext | Path, key: str) -> Path:
    """Where the shard `key` of a parent writes its output (the parent's checkpoint folder)."""
    base = ctx_or_dir.checkpoint_dir if isinstance(ctx_or_dir, JobContext) else ctx_or_dir
    return base / "shards" / f"{key}.json"


def parent_checkpoint(ctx: JobContext) -> Path:
    """A shard's view of its parent's checkpoint folder (where its output goes)."""
    if ctx.parent_id is None:
        raise ShardFailed(f"job {ctx.job_id} is a shard without a parent job")
    return ctx.settings.jobs_dir / str(ctx.parent_id) / "checkpoint"


def write_output(ctx: JobContext, data: Any) -> dict[str, Any]:
    """A shard's output into its parent's folder (atomically); the shard job's result names it."""
    path = shard_file(parent_checkpoint(ctx), ctx.shard_key or str(ctx.job_id))
    write_json_atomic(path, data, indent=None)
    return {"shard": ctx.shard_key, "parent": ctx.parent_id, "file": path.name}


def _ensure(ctx: JobContext, kind: str, specs: Sequence[ChildSpec]) -> tuple[list[int], list[int]]:
    """The children's ids in spec order (created where missing or ended badly), and the ids to enqueue."""

    def tx(session: Session) -> tuple[list[int], list[int]]:
        rows = session.exec(select(Job).where(Job.parent_id == ctx.job_id).order_by(col(Job.id))).all()
        latest = {r.shard_key: r for r in rows}  # a key's newest child wins
        ids, new = [], []
        for spec in specs:
            row = latest.get(spec.key)
            if row is None or row.status in (JobStatus.failed.value, JobStatus.cancelled.value):
                row = Job(kind=kind, queue=ctx.queue, params=spec.params, owner_id=ctx.owner_id,
                          project_id=ctx.project_id, snapshot_id=ctx.snapshot_id, max_attempts=ctx.max_attempts,
                          parent_id=ctx.job_id, shard_key=spec.key, message="queued", enqueued_at=utcnow())
                session.add(row)
                session.flush()
                service.add_lines(session, row, [service.LogLine(
                    f"{kind} {spec.key} of job {ctx.job_id} created on the {ctx.queue} queue")], attempt=0)
                new.append(int(row.id))  # type: ignore[arg-type]
            ids.append(int(row.id))  # type: ignore[arg-type]
        return ids, new

    return ctx.db.run_write(tx)


def _rows(ctx: JobContext, ids: Sequence[int]) -> list[Job]:
    with ctx.db.read() as session:
        found = {r.id: r for r in session.exec(select(Job).where(col(Job.id).in_(list(ids)))).all()}
    return [found[i] for i in ids]


def cancel_unfinished(ctx: JobContext, why: str) -> None:
    def tx(session: Session) -> None:
        service.cancel_children(session, ctx.job_id, why)

    ctx.db.run_write(tx)


def run_children(ctx: JobContext, kind: str, specs: Sequence[ChildSpec],
                 report: Callable[[float, str], None] | None = None) -> list[Any]:
    """Run `specs` as child jobs of `ctx`'s job and return their outputs (the JSON each wrote), in order.

    `report(fraction of the batch done, message)` while waiting. Raises JobCancelled (the parent is stopping:
    cancelled, lost or shut down) or ShardFailed (a child failed or was cancelled on its own)."""
    ids, new = _ensure(ctx, kind, specs)
    for child in new:
        # queue down: the parent runs it itself below (and the reaper re-sends the message later)
        with contextlib.suppress(Exception):
            queues.enqueue(ctx.settings, ctx.queue, child)
    units = [max(1, s.units) for s in specs]
    try:
        while True:
            ctx.check_stop()
            rows = _rows(ctx, ids)
            bad = [(s, r) for s, r in zip(specs, rows, strict=True)
                   if r.status in (JobStatus.failed.value, JobStatus.cancelled.value)]
            if bad:
                state = service.job_state(ctx.db, ctx.job_id)  # fresh: our own cancel explains a cancelled shard
                if state is not None and state[3]:
                    ctx.cancel_requested = True
                    raise JobCancelled("cancelled")
                spec, row = bad[0]
                raise ShardFailed(f"shard {spec.key} (job {row.id}) {row.status}"
                                  + (f": {row.error}" if row.error else ""))
            done = sum(r.status == JobStatus.succeeded.value for r in rows)
            if report is not None:
                frac = sum(u * (1.0 if r.status in FINISHED else r.progress) for u, r in zip(units, rows, strict=True))
                running = sum(r.status == JobStatus.running.value for r in rows)
                report(frac / sum(units), f"shards: {done}/{len(rows)} done, {running} running")
            if done == len(rows):
                break
            queued = [r for r in rows if r.status == JobStatus.queued.value]
            if queued and ctx.run_inline is not None:
                ctx.run_inline(int(queued[0].id))  # type: ignore[arg-type]
                continue
            ctx.pause(POLL_S)  # children run elsewhere: look again shortly
    except JobCancelled:
        if ctx.stop_reason() == "cancel":
            cancel_unfinished(ctx, f"its parent job {ctx.job_id} was cancelled")
        raise  # shutdown / lost: the children stay for whoever runs the parent next
    except ShardFailed as exc:
        cancel_unfinished(ctx, f"another shard of job {ctx.job_id} failed")
        raise ShardFailed(str(exc)) from None
    return [json.loads(shard_file(ctx, s.key).read_text()) for s in specs]

