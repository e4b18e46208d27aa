"""The job worker: threads that take "run job N" messages off the huey queues, plus heartbeat and reaper.

    worker = Worker(settings, queues=("cpu",), threads=1)
    worker.start()          # registers itself in job_worker, starts its threads
    ...
    worker.stop()           # running jobs stop at their next check and go back to the queue

Each thread polls its queues in order (gpu before cpu when it serves both) and runs one job at a time through
huey's ``execute`` (the task body is app.jobs.executor.execute_job). One more thread writes the heartbeat of the
worker and of its running jobs every DASIP_JOB_HEARTBEAT_S and runs the reaper (app.jobs.service.reap), so any
live worker puts the jobs of a dead one back in the queue.

`dasip serve` runs the same code in a child process (`python -m app.jobs worker --parent-pid PID`), so training
never shares the web server's interpreter; its own process also runs a Reaper thread.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Sequence

from app.core.config import Settings
from app.core.db import get_database, migrate
from app.jobs import active_learning, queues, service
from app.jobs.config import job_config
from app.jobs.executor import execute_job
from app.jobs.kinds.imports import waiting_uploads
from app.models import JobWorker
from app.services.imports import sweep_uploads

log = logging.getLogger(__name__)
UPLOAD_SWEEP_S = 600.0  # how often the reaper looks for abandoned uploads


def setup_logging() -> None:
    """A worker's log: its own lines and the jobs' at INFO; alembic's plugin and context chatter (printed on
    every start by the migration check) only when it warns."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("alembic").setLevel(logging.WARNING)

_current = threading.local()  # the Worker of a job thread (huey's execute() only passes the job id)


def _run_message(job_id: int) -> None:
    worker: Worker | None = getattr(_current, "worker", None)
    if worker is None:
        raise RuntimeError("job message executed outside a dasip worker thread")
    worker.run_job(job_id)


queues.set_runner(_run_message)


def detect_gpus() -> int:
    try:
        import torch

        return int(torch.cuda.device_count()) if torch.cuda.is_available() else 0
    except Exception:  # noqa: BLE001 - no torch, no GPU
        return 0


def default_queues() -> list[str]:
    return ["gpu", "cpu"] if detect_gpus() else ["cpu"]


def parse_queues(text: str | Sequence[str] | None) -> list[str]:
    """"cpu,gpu" -> ["gpu", "cpu"] (gpu first: a thread that serves both takes GPU work first)."""
    if text is None or text == "auto" or text == ["auto"]:
        return default_queues()
    names = [q.strip() for q in (text.split(",") if isinstance(text, str) else text) if q.strip()]
    bad = [q for q in names if q not in queues.QUEUES]
    if bad or not names:
        raise ValueError(f"--queues: {', '.join(bad) or 'nothing'} is not a queue (use cpu, gpu or cpu,gpu)")
    return [q for q in ("gpu", "cpu") if q in names]


class Reaper:
    """A thread that runs app.jobs.service.reap every heartbeat period (`dasip serve` has one)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.db = get_database(settings)
        self.cfg = job_config(settings)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_sweep = -math.inf

    def run_once(self) -> dict[str, list[int]]:
        out = service.reap(self.db, self.settings)
        for what, ids in out.items():
            if ids:
                log.warning("reaper: %s jobs %s", what, ids)
        if time.monotonic() - self._last_sweep >= UPLOAD_SWEEP_S:
            self._last_sweep = time.monotonic()
            self.sweep_uploads()
        try:  # retrain every N new consensus labels, then refresh the suggestions (app.jobs.active_learning)
            active_learning.tick(self.db, self.settings)
        except Exception:  # noqa: BLE001 - active learning must never stop the reaper
            log.exception("active learning round failed")
        return out

    def sweep_uploads(self) -> list[str]:
        """Remove day-old uploads that no queued import job needs (a job cancelled before it ran left them)."""
        removed = sweep_uploads(self.settings, waiting_uploads(self.db))
        if removed:
            log.info("reaper: removed %d abandoned upload(s): %s", len(removed), ", ".join(removed))
        return removed

    def _loop(self) -> None:
        while not self._stop.wait(self.cfg.heartbeat_s):
            try:
                self.run_once()
            except Exception:  # noqa: BLE001 - a DB hiccup must not end the reaper
                log.exception("reaper round failed")

    def start(self) -> Reaper:
        self._thread = threading.Thread(target=self._loop, name="dasip-reaper", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)


class Worker:
    def __init__(self, settings: Settings, queues: Sequence[str] | None = None, threads: int = 1,
                 worker_id: str | None = None, reaper: bool = True) -> None:
        if threads < 1:
            raise ValueError(f"--workers: must be at least 1, got {threads}")
        self.settings = settings
        self.db = get_database(settings)
        self.cfg = job_config(settings)
        self.queues = parse_queues(list(queues) if queues is not None else None)
        self.threads = threads
        self.id = worker_id or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self.gpus = detect_gpus() if "gpu" in self.queues else 0
        self.stopping = threading.Event()
        self.running: set[int] = set()
        self._threads: list[threading.Thread] = []
        self._reaper = Reaper(settings) if reaper else None
        self.finished: list[tuple[int, str | None]] = []  # (job id, final status) in order, for logs and tests

    # ---------------------------------------------------------------------------------------------- life

    def start(self) -> Worker:
        for q in self.queues:
            queues.get_queue(self.settings, q)  # a bad DASIP_QUEUE_URL fails here, not in a thread
        service.register_worker(self.db, JobWorker(id=self.id, host=socket.gethostname(), pid=os.getpid(),
                                                   queues=list(self.queues), threads=self.threads, gpus=self.gpus))
        for i in range(self.threads):
            t = threading.Thread(target=self._loop, name=f"dasip-job-{i + 1}", daemon=True)
            t.start()
            self._threads.append(t)
        beat = threading.Thread(target=self._beat, name="dasip-heartbeat", daemon=True)
        beat.start()
        self._threads.append(beat)
        log.info("worker %s started: queues %s, %d thread(s), %d GPU(s)", self.id, ",".join(self.queues),
                 self.threads, self.gpus)
        return self

    def stop(self, timeout: float | None = 60.0) -> None:
        """Stop taking messages; running jobs stop at their next check and go back to the queue."""
        self.stopping.set()
        deadline = None if timeout is None else time.monotonic() + timeout
        for t in self._threads:
            t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        try:
            service.worker_stopped(self.db, self.id)
        except Exception:  # noqa: BLE001 - the reaper marks it gone later anyway
            log.exception("could not mark worker %s stopped", self.id)
        log.info("worker %s stopped", self.id)

    def alive(self) -> bool:
        return any(t.is_alive() for t in self._threads)

    # ---------------------------------------------------------------------------------------------- threads

    def run_job(self, job_id: int) -> None:
        status = execute_job(self.db, self.settings, job_id, self.id, stopping=self.stopping, running=self.running)
        self.finished.append((job_id, status))
        if status is not None:
            log.info("job %s: %s", job_id, status)

    def _loop(self) -> None:
        _current.worker = self
        hueys = [queues.get_queue(self.settings, q) for q in self.queues]
        delay = 0.05
        while not self.stopping.is_set():
            took = False
            for h in hueys:
                if self.stopping.is_set():
                    break
                try:
                    task = h.dequeue()
                except Exception:  # noqa: BLE001 - queue storage unreachable: wait and poll again
                    log.exception("cannot read the %s queue", h.name)
                    self.stopping.wait(min(5.0, self.cfg.poll_s * 5))
                    continue
                if task is None:
                    continue
                took = True
                try:
                    h.execute(task)
                except Exception:  # noqa: BLE001 - huey logs it; the job row says what happened
                    log.exception("job message %s failed", task.id)
                break  # after a job, look at the first (gpu) queue again
            if took:
                delay = 0.05
            else:
                self.stopping.wait(delay)
                delay = min(delay * 1.5, self.cfg.poll_s)

    def _beat(self) -> None:
        last_reap = 0.0
        while not self.stopping.wait(self.cfg.heartbeat_s):
            try:
                service.heartbeat(self.db, self.id, sorted(self.running))
            except Exception:  # noqa: BLE001 - a missed beat is survivable; the next one may pass
                log.exception("heartbeat of worker %s failed", self.id)
            if self._reaper is not None and time.monotonic() - last_reap >= self.cfg.heartbeat_s:
                last_reap = time.monotonic()
                try:
                    self._reaper.run_once()
                except Exception:  # noqa: BLE001
                    log.exception("reaper round failed")
        # One last beat so running jobs look alive until they are handed back.
        with contextlib.suppress(Exception):
            service.heartbeat(self.db, self.id, sorted(self.running))


def preload_triton() -> None:
    """Import triton (through torchvision.ops) before any job renders with MuJoCo.

    Seen here: importing triton after MuJoCo's OSMesa renderer was loaded crashes the process (segfault in
    triton/knobs.py; both bring their own LLVM). A worker runs classifier jobs (torchvision imports triton) and,
    later, rollout jobs (MuJoCo) in one process, so it takes triton first; the other order is safe.
    """
    with contextlib.suppress(Exception):  # no torchvision: nothing to protect
        import torchvision.ops  # noqa: F401


def run_worker(settings: Settings, queues_arg: str | None = None, threads: int = 1,
               parent_pid: int | None = None) -> None:
    """Run a worker in this process until SIGINT/SIGTERM (or until ``parent_pid`` exits); the CLI's body."""
    preload_triton()
    migrate(settings)
    worker = Worker(settings, parse_queues(queues_arg), threads=threads).start()
    stop = threading.Event()

    def on_signal(signum, _frame) -> None:  # type: ignore[no-untyped-def]
        if stop.is_set():  # a second signal: leave now (the reaper requeues what was running)
            os._exit(1)
        log.warning("signal %s: stopping worker %s (running jobs go back to the queue)", signum, worker.id)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    while not stop.wait(1.0):
        if parent_pid is not None and os.getppid() != parent_pid:
            log.warning("the parent process %s is gone: stopping worker %s", parent_pid, worker.id)
            break
    worker.stop()


def start_embedded_worker(settings: Settings, queues_arg: str = "auto", threads: int = 1):  # type: ignore[no-untyped-def]
    """The worker of `dasip serve`: a child process (`python -m app.jobs worker`) on the same settings."""
    cfg = job_config(settings)
    env = {**os.environ, "DASIP_DATA_DIR": str(settings.data_dir), "DASIP_DATABASE_URL": settings.database_url,
           "DASIP_QUEUE_URL": settings.queue_url, "DASIP_QUEUE_NAME": cfg.queue_name,
           "DASIP_JOB_HEARTBEAT_S": str(cfg.heartbeat_s), "DASIP_JOB_STALE_S": str(cfg.stale_s),
           "DASIP_JOB_POLL_S": str(cfg.poll_s), "DASIP_JOB_MAX_ATTEMPTS": str(cfg.max_attempts)}
    cmd = [sys.executable, "-m", "app.jobs", "worker", "--queues", queues_arg, "--workers", str(threads),
           "--parent-pid", str(os.getpid())]
    return subprocess.Popen(cmd, env=env)


def stop_embedded_worker(proc, timeout: float = 60.0) -> None:  # type: ignore[no-untyped-def]
    """SIGTERM (running jobs go back to the queue), then SIGKILL if it does not leave in time."""
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


@contextlib.contextmanager
def serve_jobs(settings: Settings, *, worker: bool = True):  # type: ignore[no-untyped-def]
    """What `dasip serve` runs beside the web app: a reaper thread and, unless --no-worker, the embedded worker."""
    reaper = Reaper(settings).start()
    proc = start_embedded_worker(settings) if worker else None
    try:
        yield proc
    finally:
        stop_embedded_worker(proc)
        reaper.stop()
