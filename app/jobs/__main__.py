"""`python -m app.jobs worker [--queues cpu,gpu] [--workers N] [--parent-pid PID]`: a standalone worker.

`dasip serve` starts its embedded worker this way; `dasip worker` is the same for people.
"""

from __future__ import annotations

import argparse
import sys

from app.core.config import get_settings
from app.jobs.worker import run_worker, setup_logging


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m app.jobs")
    sub = parser.add_subparsers(dest="command", required=True)
    w = sub.add_parser("worker", help="run a job worker until SIGINT/SIGTERM")
    w.add_argument("--queues", default="auto", help="cpu, gpu or cpu,gpu (auto: gpu too when CUDA is there)")
    w.add_argument("--workers", type=int, default=1, help="jobs run at the same time")
    w.add_argument("--parent-pid", type=int, default=None, help="stop when this process is gone")
    args = parser.parse_args(argv)
    setup_logging()

    try:
        run_worker(get_settings(), None if args.queues == "auto" else args.queues, args.workers, args.parent_pid)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
