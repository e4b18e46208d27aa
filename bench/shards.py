"""Sharded rollouts and calibrations through the job queue: 1 worker against 2 workers (1 thread each).

For each of a rollout job and a calibrate job (the committed Push-T checkpoint and CNN artifact, imported into a
throwaway data dir on SQLite + SqliteHuey): the unsharded job on 1 worker process, then the same job with
`shards` = 2 on 2 worker processes (`python -m app.jobs worker --workers 1`, OMP_NUM_THREADS=1 each). Reports
the wall time from submission to the finished job, the speed-up, whether the calibration chose the same
mapping, and how many rollout episodes behaved differently (with vector > 1 the shards group their episodes'
policy calls differently, and float32 rounding of a batched network can change an episode).

    nice -n 10 .venv/bin/python bench/shards.py [--episodes 16] [--val-episodes 16] [--vector 8] [--shards 2]

Writes bench/out/shards.json and bench/out/shards.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "bench" / "out"
# docs/results.md, "The calibrated mapping": max = 25 Euler steps + an Euler last step (26 NFE a call)
CALIBRATED = {"I": "1:euler:ode:euler", "N": "5:euler:ode:none", "C": "25:euler:ode:euler", "E": "5:euler:ode:euler"}


def write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp-bench")
    tmp.write_text(text)
    os.replace(tmp, path)


def _env(data: Path) -> dict[str, str]:
    return {**os.environ, "DASIP_DATA_DIR": str(data), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
            "DASIP_JOB_POLL_S": "0.2", "DASIP_JOB_HEARTBEAT_S": "2", "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}


def _setup(data: Path, artifact: Path) -> tuple[Any, Any, str]:
    os.environ.update(_env(data))
    from app.core.config import reset_settings_cache
    from app.core.db import get_database, migrate

    reset_settings_cache()
    from app.core.config import get_settings

    settings = get_settings()
    migrate(settings)
    db = get_database(settings)
    from app.models import Artifact
    from app.services.artifacts import new_artifact_id, summarize_metrics
    from classifiers.artifact import read_manifest

    art_id = new_artifact_id()
    settings.artifacts_dir.mkdir(parents=True, exist_ok=True)
    shutil.copytree(artifact, settings.artifacts_dir / art_id)
    manifest = read_manifest(settings.artifacts_dir / art_id)
    with db.write() as session:
        session.add(Artifact(id=art_id, kind=manifest.kind, name=artifact.name, path=f"artifacts/{art_id}",
                             classes=list(manifest.classes), metrics=summarize_metrics(manifest.metrics),
                             mapping_version=manifest.mapping_version))
    return settings, db, art_id


def _workers(data: Path, n: int, logs: Path) -> list[subprocess.Popen]:
    procs = []
    for i in range(n):
        log = open(logs / f"worker-{n}-{i + 1}.log", "ab")  # noqa: SIM115 - the process owns it until it ends
        procs.append(subprocess.Popen([sys.executable, "-m", "app.jobs", "worker", "--queues", "cpu", "--workers", "1"],
                                      cwd=ROOT, env=_env(data), stdout=log, stderr=subprocess.STDOUT))
    return procs


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(60)
        except subprocess.TimeoutExpired:
            p.kill()


def _wait_workers(settings: Any, db: Any, n: int) -> None:
    from app.jobs.service import workers

    deadline = time.monotonic() + 1800  # a loaded machine takes minutes to import torch; not timed
    while sum(w["alive"] for w in workers(db, settings)) != n:
        if time.monotonic() > deadline:
            raise SystemExit(f"not {n} live workers (see bench/out/shards-logs/)")
        time.sleep(0.5)


def _timed(settings: Any, db: Any, kind: str, params: dict[str, Any], n_workers: int) -> dict[str, Any]:
    """Submit one job to the running workers and wait for it; wall time from submission to its end."""
    from app.jobs.service import get_job
    from app.jobs.submit import submit_job

    _wait_workers(settings, db, n_workers)
    load = os.getloadavg()
    t0 = time.perf_counter()
    job_id = submit_job(db, settings, kind, params, owner_id=None, via="cli")
    while not (job := get_job(db, job_id, log_after=None))["finished"]:
        time.sleep(0.5)
    wall = time.perf_counter() - t0
    if job["status"] != "succeeded":
        raise SystemExit(f"{kind} job {job_id} {job['status']}: {job['error']}")
    return {"job": job_id, "workers": n_workers, "shards": params.get("shards", 1), "wall_s": wall,
            "load_before": [round(x, 2) for x in load], "load_after": [round(x, 2) for x in os.getloadavg()],
            "result": job["result"]}


def _row(settings: Any, kind: str, one: dict[str, Any], two: dict[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {"one_worker": one, "two_workers": two, "speedup": one["wall_s"] / two["wall_s"]}
    if kind == "calibrate":
        row["same_mapping"] = one["result"]["mapping"] == two["result"]["mapping"]
        row["mapping"] = {"unsharded": one["result"]["mapping"], "sharded": two["result"]["mapping"]}
        return row
    from policy.runtime import compare_episodes

    res = [json.loads((settings.data_dir / "rollouts" / str(r["job"]) / "result.json").read_text()) for r in (one, two)]
    row["episodes_compared"] = compare_episodes(*res)
    row["success"] = {m: [r["summary"]["modes"][m]["n_success"] for r in res] for m in res[0]["order"]}
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", default="repo-pusht_lowdim_v2", help="a policy id (repo-NAME: checkpoints/NAME)")
    ap.add_argument("--artifact", type=Path, default=ROOT / "checkpoints" / "pusht_cnn")
    ap.add_argument("--episodes", type=int, default=16, help="rollout episodes (env seeds 100000..)")
    ap.add_argument("--modes", default="max,adaptive")
    ap.add_argument("--val-episodes", type=int, default=16, help="calibration validation episodes (300000..)")
    ap.add_argument("--grid", default="1:euler:ode:none,5:euler:ode:none")
    ap.add_argument("--mapping", default=json.dumps(CALIBRATED),
                    help="label -> triple (JSON; default: docs/results.md's calibrated Push-T mapping)")
    ap.add_argument("--vector", type=int, default=8)
    ap.add_argument("--shards", type=int, default=2)
    ap.add_argument("--max-steps", type=int, default=None, help="cut episodes short (a quick check)")
    ap.add_argument("--only", choices=["rollout", "calibrate"], default=None)
    args = ap.parse_args()
    logs = OUT / "shards-logs"
    logs.mkdir(parents=True, exist_ok=True)
    data = Path(tempfile.mkdtemp(prefix="dasip-shards-"))
    settings, db, art = _setup(data, args.artifact)
    common = {"policy": args.policy, "vector": args.vector, "threads": 1, "max_steps": args.max_steps,
              "mapping": json.loads(args.mapping)}
    jobs = {"rollout": ("rollout", {**common, "classifiers": [art], "modes": args.modes, "episodes": args.episodes}),
            "calibrate": ("calibrate", {**common, "classifier": art, "episodes": args.val_episodes,
                                        "grid": args.grid.split(","), "dry_run": True, "flat": False})}
    rows: dict[str, Any] = {}
    wanted = [name for name in jobs if not args.only or name == args.only]
    # two workers start once (minutes of imports on a loaded machine); the sharded jobs run on both, then the
    # second stops and the unsharded jobs run on the first alone
    procs = _workers(settings.data_dir, 2, logs)
    try:
        two = {name: _timed(settings, db, jobs[name][0], {**jobs[name][1], "shards": args.shards}, 2)
               for name in wanted}
        _stop(procs[1:])
        one = {name: _timed(settings, db, jobs[name][0], jobs[name][1], 1) for name in wanted}
    finally:
        _stop(procs)
    for name in wanted:
        row = _row(settings, jobs[name][0], one[name], two[name])
        rows[name] = row
        print(f"{name}: 1 worker {one[name]['wall_s']:.1f} s, {args.shards} shards on 2 workers "
              f"{two[name]['wall_s']:.1f} s -> {row['speedup']:.2f}x", flush=True)
    out = {"args": vars(args) | {"artifact": str(args.artifact)}, "date": time.strftime("%Y-%m-%d %H:%M UTC",
                                                                                          time.gmtime()),
           "cpus": os.cpu_count(), "rows": rows}
    write_text(OUT / "shards.json", json.dumps(out, indent=1, default=str) + "\n")
    md = ["# Sharded runs: 1 worker against 2 workers (1 thread each)", "",
          f"`nice -n 10 .venv/bin/python bench/shards.py --episodes {args.episodes} --val-episodes "
          f"{args.val_episodes} --vector {args.vector} --shards {args.shards}"
          + (f" --max-steps {args.max_steps}" if args.max_steps else "") + f"` ({out['date']}, {os.cpu_count()} "
          "CPUs, policy " + args.policy + ")", "",
          "| run | 1 worker, unsharded (s) | 2 workers, sharded (s) | speed-up | load avg (1 min) before / after | "
          "same result |", "|---|---:|---:|---:|---|---|"]
    for name, row in rows.items():
        one, two = row["one_worker"], row["two_workers"]
        if name == "calibrate":
            same = "same mapping" if row["same_mapping"] else "MAPPING DIFFERS"
        else:
            modes = row["episodes_compared"]["modes"]
            changed = sum(m["ended_differently"] for m in modes.values())
            total = sum(m["episodes"] for m in modes.values())
            same = f"{changed} of {total} episodes ended differently"
        md.append(f"| {name} | {one['wall_s']:.1f} | {two['wall_s']:.1f} | {row['speedup']:.2f}x | "
                  f"{one['load_before'][0]} / {one['load_after'][0]}, {two['load_before'][0]} / "
                  f"{two['load_after'][0]} | {same} |")
    write_text(OUT / "shards.md", "\n".join(md) + "\n")
    print("\n".join(md))
    shutil.rmtree(data, ignore_errors=True)


if __name__ == "__main__":
    main()
