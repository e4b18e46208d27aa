"""The job lifecycle on both stacks (SQLite + SqliteHuey, PostgreSQL + RedisHuey): enqueue, progress, succeed,
fail with a message, cancel (queued and running), lost messages, duplicate messages, a graceful worker stop,
and `kill -9` of a worker process mid-job (the reaper requeues, a second worker resumes from the checkpoint)."""

from __future__ import annotations

import datetime as dt
import re
import threading

import pytest
from sqlmodel import select

from app.jobs import executor, queues, service
from app.jobs.submit import submit_job
from app.models import Artifact, Job, utcnow
from tests.support.jobs import log_text, wait_finished, wait_for, wait_job_dir_removed

FAST = {"epochs": 3, "latency_runs": 5}
# Long enough to be caught mid-training; patience never stops it early.
LONG = {"epochs": 400, "patience": 1000, "batch_size": 8, "latency_runs": 5}
# Queue-storage independent paths of the DB logic: one stack is enough.
SQLITE_ONLY = pytest.mark.parametrize("backend", ["sqlite"], indirect=True)


def submit(db, settings, params, project="toy", kind="train-cnn", **kw) -> int:  # type: ignore[no-untyped-def]
    return submit_job(db, settings, kind, {"project": project, **params}, owner_id=None, via="cli", **kw)


def artifact_rows(db) -> list[Artifact]:  # type: ignore[no-untyped-def]
    with db.read() as session:
        return list(session.exec(select(Artifact)).all())


def published(settings) -> list[str]:  # type: ignore[no-untyped-def]
    d = settings.artifacts_dir
    return sorted(p.name for p in d.iterdir()) if d.is_dir() else []


def epoch_of(db, job_id: int) -> int:  # type: ignore[no-untyped-def]
    found = re.findall(r"epoch (\d+)/", log_text(db, job_id))
    return int(found[-1]) if found else 0


def test_a_job_runs_through_the_queue_with_progress_and_publishes_its_artifact(db, settings, toy_project, worker) -> None:
    job_id = submit(db, settings, FAST)
    queued = service.get_job(db, job_id)
    assert queued["status"] == "queued" and queued["attempts"] == 0
    assert job_id in queues.pending_job_ids(settings, "cpu")
    worker()
    job = wait_finished(db, job_id)
    assert job["status"] == "succeeded", job["error"]
    assert job["progress"] == 1.0 and job["attempts"] == 1
    log = log_text(db, job_id)
    # progress reached the log epoch by epoch, in order
    assert [int(e) for e in re.findall(r"epoch (\d+)/3", log)] == [1, 2, 3]
    assert "froze the consensus labels of project toy" in log
    [art] = job["artifacts"]
    rows = artifact_rows(db)
    assert [r.id for r in rows] == [art] and rows[0].job_id == job_id and rows[0].snapshot_id == job["snapshot_id"]
    assert published(settings) == [art]
    assert job["result"]["summary"]["n"] == rows[0].metrics["n"] > 0
    wait_job_dir_removed(settings, job_id)  # scratch and checkpoints are gone


def test_a_failing_job_says_why_and_keeps_the_traceback_in_its_log(db, settings, toy_project, worker) -> None:
    frames = sorted(p for p in settings.frames_dir.rglob("*.png"))
    frames[0].unlink()  # the frames store lost a file after the snapshot was taken
    job_id = submit(db, settings, FAST)
    worker()
    job = wait_finished(db, job_id)
    assert job["status"] == "failed"
    assert "frame image missing from the frames store" in job["error"] and frames[0].name in job["error"]
    log = log_text(db, job_id)
    assert "failed: frame image missing" in log and "Traceback (most recent call last)" in log
    assert artifact_rows(db) == [] and published(settings) == []


def test_a_queued_job_cancels_at_once_and_its_message_is_then_ignored(db, settings, toy_project, worker) -> None:
    job_id = submit(db, settings, FAST)
    service.cancel_job(db, job_id, None, None)
    job = service.get_job(db, job_id)
    assert job["status"] == "cancelled" and job["finished_at"] is not None
    w = worker()
    wait_for(lambda: (job_id, None) in w.finished, 60, what="the worker to take the message")
    job = service.get_job(db, job_id)
    assert job["status"] == "cancelled" and job["attempts"] == 0
    assert artifact_rows(db) == []


def test_a_running_job_cancels_within_seconds_and_leaves_no_artifact(db, settings, toy_project, worker) -> None:
    job_id = submit(db, settings, LONG)
    worker()
    wait_for(lambda: epoch_of(db, job_id) >= 1, 120, what="the first epoch")
    service.cancel_job(db, job_id, None, None)
    asked = utcnow()
    job = wait_finished(db, job_id, timeout=60)
    assert job["status"] == "cancelled"
    assert epoch_of(db, job_id) < LONG["epochs"]
    assert "cancel requested" in log_text(db, job_id)
    took = dt.datetime.fromisoformat(job["finished_at"]) - asked
    assert took < dt.timedelta(seconds=60)  # cooperative: the next should_stop() check, not the end of training
    assert artifact_rows(db) == [] and published(settings) == []
    wait_job_dir_removed(settings, job_id)


@SQLITE_ONLY
def test_a_finished_job_folder_goes_after_its_final_status(db, settings, toy_project, worker, monkeypatch) -> None:
    """The executor records how a job ended, then removes its folder (until that record the folder may be the one
    of a worker that took the job over), so a test that sees the job finished waits for the folder to go. Here the
    removal is held back, as a loaded machine can: the status is there, the folder still is, then it goes."""
    release = threading.Event()
    clean = executor._clean

    def held(ctx, finished: bool) -> None:  # type: ignore[no-untyped-def]
        release.wait(60)
        clean(ctx, finished)

    monkeypatch.setattr(executor, "_clean", held)
    job_id = submit(db, settings, FAST)
    worker()
    try:
        assert wait_finished(db, job_id)["status"] == "succeeded"
        assert (settings.jobs_dir / str(job_id)).exists()
    finally:
        release.set()
    wait_job_dir_removed(settings, job_id)


@SQLITE_ONLY
def test_duplicate_messages_run_a_job_once(db, settings, toy_project, worker) -> None:
    job_id = submit(db, settings, FAST)
    for _ in range(3):
        queues.enqueue(settings, "cpu", job_id)
    a, b = worker(), worker()
    job = wait_finished(db, job_id)
    wait_for(lambda: len(a.finished) + len(b.finished) == 4, 60, what="all four messages")
    assert job["status"] == "succeeded" and job["attempts"] == 1
    assert len(artifact_rows(db)) == 1
    assert sorted(s for _, s in a.finished + b.finished if s) == ["succeeded"]


@SQLITE_ONLY
def test_a_lost_message_is_sent_again_by_the_reaper(db, settings, toy_project, worker) -> None:
    job_id = submit(db, settings, FAST)
    queues.get_queue(settings, "cpu").storage.flush_queue()  # the message is gone (e.g. a worker died holding it)
    assert job_id not in queues.pending_job_ids(settings, "cpu")
    out = service.reap(db, settings, now=utcnow() + dt.timedelta(minutes=5))
    assert out["redispatched"] == [job_id]
    assert job_id in queues.pending_job_ids(settings, "cpu")
    worker()
    assert wait_finished(db, job_id)["status"] == "succeeded"


@SQLITE_ONLY
def test_a_stopping_worker_hands_its_job_back_and_the_next_one_resumes(db, settings, toy_project, worker) -> None:
    job_id = submit(db, settings, {**LONG, "epochs": 12})
    first = worker()
    wait_for(lambda: epoch_of(db, job_id) >= 2, 120, what="two epochs")
    first.stop()
    job = service.get_job(db, job_id)
    assert job["status"] == "queued" and job["attempts"] == 0  # a graceful stop does not use up an attempt
    assert "is shutting down: back on the queue" in log_text(db, job_id)
    worker()
    job = wait_finished(db, job_id)
    assert job["status"] == "succeeded", job["error"]
    assert re.search(r"resumed after epoch [1-9]", log_text(db, job_id))


@pytest.mark.slow
def test_kill_9_of_a_worker_process_requeues_and_a_second_worker_resumes(db, settings, toy_project,
                                                                         worker_process) -> None:
    """Two jobs on one worker process; kill -9 it. The job with attempts left is requeued by the second worker's
    reaper and finishes from its checkpoint; the job out of attempts fails with a message."""
    resumable = submit(db, settings, {**LONG, "epochs": 20})
    doomed = submit(db, settings, LONG, max_attempts=1)
    first = worker_process(workers=2)
    wait_for(lambda: epoch_of(db, resumable) >= 2 and epoch_of(db, doomed) >= 1, 240,
             what=lambda: f"both jobs to train on worker 1\n{first.output()[-2000:]}")
    assert (settings.jobs_dir / str(resumable) / "checkpoint" / "train_state.pt").is_file()
    first.kill9()
    assert service.get_job(db, resumable)["status"] == "running"  # nobody knows yet: huey does not redeliver
    assert artifact_rows(db) == [] and published(settings) == []

    second = worker_process()
    job = wait_finished(db, resumable, timeout=300)
    assert job["status"] == "succeeded", f"{job['error']}\n{second.output()[-3000:]}"
    assert job["attempts"] == 2
    log = log_text(db, resumable)
    assert re.search(r"stopped sending heartbeats \(last at [^)]+\) during attempt 1 of 3: back on the queue", log)
    resumed = int(re.search(r"resumed after epoch (\d+)", log).group(1))  # type: ignore[union-attr]
    assert 2 <= resumed < 20  # the checkpoint of the killed attempt, not a fresh start
    # only the finished run's artifact exists, in the registry and on disk
    rows = artifact_rows(db)
    assert [r.id for r in rows] == job["artifacts"] and published(settings) == job["artifacts"]
    from classifiers.artifact import read_manifest

    manifest = read_manifest(settings.artifacts_dir / rows[0].id)
    assert manifest.metrics["training"]["resumed_from_epoch"] == resumed
    assert manifest.metrics["training"]["epochs_run"] == 20
    with db.read() as session:
        assert session.get(Job, resumable).worker_id.split(":")[1] == str(second.pid)  # type: ignore[union-attr]

    lost = wait_finished(db, doomed, timeout=60)
    assert lost["status"] == "failed" and lost["attempts"] == 1
    assert "stopped sending heartbeats" in lost["error"] and "no attempts left" in lost["error"]
    assert lost["artifacts"] == []
