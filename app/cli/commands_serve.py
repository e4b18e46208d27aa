"""`dasip serve`: first-run bootstrap, then the web app under uvicorn, in one or several processes.

With `--workers N` (default: one per usable core, at most MAX_DEFAULT_WORKERS) this process becomes uvicorn's
supervisor: it binds the port, starts N server processes (spawned, not forked) that share the socket and each
build the app with `app.main:served_app`, and restarts one that dies. Everything that must exist once runs here,
in the supervisor, before and beside them: migrations, the first-run bootstrap, the reaper and the embedded job
worker (one child process, however many server processes there are). What the server processes share lives
in the database (votes, leases, exactly-k, login throttling) and in the data dir (images, the auth epoch of
app.core.auth_cache), so any process can answer any request.
"""

from __future__ import annotations

import os
import socket

import typer

from app.cli.groups import CliError, root
from app.core.config import get_settings
from app.jobs.config import JobConfigError, job_config

MAX_DEFAULT_WORKERS = 8  # more SQLite writers mostly queue for its one write lock; ask for more explicitly


def default_workers() -> int:
    """One server process per core this process may run on (its CPU affinity, so a container's limit counts)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_DEFAULT_WORKERS))


def _check_bind(host: str, port: int) -> None:
    """Bind once before the slow start (migrations, demo), so a taken port or a bad host is one clear line."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise CliError(f"--host {host}: {exc.strerror}") from None
    family, _, _, _, address = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does
        try:
            sock.bind(address)
        except OSError as exc:
            raise CliError(f"cannot listen on {host}:{port}: {exc.strerror}") from None


@root.command("serve")
def serve(
    host: str = typer.Option(None, "--host", help="default DASIP_HOST or 127.0.0.1"),
    port: int = typer.Option(None, "--port", help="default DASIP_PORT or 8000"),
    worker: bool = typer.Option(True, "--worker/--no-worker", help="also run a job worker (a child process)"),
    workers: int = typer.Option(None, "--workers", help="web server processes (default: one per core, at most "
                                f"{MAX_DEFAULT_WORKERS}); the job worker still starts once"),
    demo: bool = typer.Option(None, "--demo/--no-demo", help="override DASIP_DEMO for the first run"),
    access_log: bool = typer.Option(False, "--access-log/--no-access-log"),
) -> None:
    """Migrate, create the admin (and on a new data dir the demo project), then serve."""
    # uvicorn, the FastAPI app and huey load here, not when `dasip --help` or another command starts
    import uvicorn

    from app.bootstrap import BootstrapError, bootstrap
    from app.jobs.queues import QueueConfigError, get_queue
    from app.main import create_app

    settings = get_settings()
    host, port = host or settings.host, port or settings.port
    if not 1 <= port <= 65535:
        raise CliError(f"--port: {port} is not a TCP port (1-65535)")
    workers = default_workers() if workers is None else workers
    if not 1 <= workers <= 256:
        raise CliError(f"--workers: {workers} is not a number of processes (1-256)")
    if settings.data_dir.exists() and not settings.data_dir.is_dir():
        raise CliError(f"DASIP_DATA_DIR {settings.data_dir}: is a file, not a folder")
    try:  # the job settings and queue URL, before anything starts (the reaper would die on them in a thread)
        job_config(settings)
        get_queue(settings, "cpu")
    except (JobConfigError, QueueConfigError) as exc:
        raise CliError(str(exc)) from None
    _check_bind(host, port)
    try:
        bootstrap(settings, demo=demo)
    except BootstrapError as exc:
        raise CliError(str(exc)) from None
    from app.jobs.worker import serve_jobs

    # uvicorn would believe X-Forwarded-For from 127.0.0.1 by default, so anyone on the machine could pick the
    # address the login throttle counts. The app reads forwarded headers itself, and only from
    # DASIP_TRUSTED_PROXIES.
    options = {"host": host, "port": port, "log_level": "info", "access_log": access_log, "proxy_headers": False}
    with serve_jobs(settings, worker=worker):  # the reaper, and the job worker in a child process: once
        if workers == 1:
            uvicorn.run(create_app(settings, run_migrations=False), **options)
        else:  # each process imports the app itself (uvicorn spawns them), from the same DASIP_* environment
            uvicorn.run("app.main:served_app", factory=True, workers=workers, **options)
