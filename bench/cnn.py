"""Benchmark of the CNN difficulty classifier through the whole studio pipeline, per task (Push-T, Lift).

    .venv/bin/python bench/cnn.py [--tasks pusht,lift] [--pusht-episodes 200] [--lift-episodes 8] [--every N]
                                  [--annotators 5] [--votes-per-frame 3] [--accuracy 0.85] [--epochs 100]
                                  [--image-size 32] [--threads 1] [--quick]

For each task: record scripted-expert episodes (policy.record, cached under bench/out/cache/), import them into a
project of a temporary data dir (SQLite), let simulated annotators (85 % accurate, 3 votes per frame) label every
frame, freeze a snapshot and run a train-cnn job through the job executor (the same code a worker runs) with the
paper's two studies on. Reported: test accuracy on the held-out episodes against the consensus labels and
against the oracle's phases, the majority-class baseline, latency per frame on one thread (a 32x32 frame and a
stored-size frame), training time for 2,000 images, and the data-efficiency and noise tables shaped like the
paper's appendix tables. Writes bench/out/cnn.json and bench/out/cnn.md and prints the tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

OUT = Path(__file__).resolve().parent / "out"
SIZES = (100, 200, 300, 500, 2000)
SIGMAS = (0.0, 0.05, 0.15, 0.30, 2.0)
# frame stride per task: a Push-T episode is ~150 steps at 10 Hz (neighbouring frames are near duplicates), Lift ~40
EVERY = {"pusht": 5, "lift": 1}


def recorded(task: str, episodes: int, seed: int) -> Path:
    from policy.record import record

    cache = OUT / "cache" / f"{task}-{episodes}-seed{seed}"
    if not cache.exists():
        cache.parent.mkdir(parents=True, exist_ok=True)
        size = 96 if task == "pusht" else 84
        record(task, episodes, cache, seed=seed, image_size=size, progress=True)
    return cache


def episodes_of(task: str, args: argparse.Namespace) -> int:
    return args.pusht_episodes if task == "pusht" else args.lift_episodes


def run_task(task: str, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    from app.core.config import Settings
    from app.core.db import get_database, migrate
    from app.jobs import service
    from app.jobs.executor import execute_job
    from app.jobs.submit import submit_job
    from app.services.imports import import_path
    from app.services.projects import create_project
    from app.services.simulate import simulate_annotators
    from app.services.snapshots import load_snapshot
    from classifiers.artifact import load_artifact, read_manifest

    t0 = time.perf_counter()
    store = recorded(task, episodes_of(task, args), args.seed)
    t_record = time.perf_counter() - t0
    data_dir = work / task
    settings = dataclasses.replace(Settings.from_env(), data_dir=data_dir, database_url=f"sqlite:///{data_dir}/dasip.db",
                                   queue_url=f"sqlite:///{data_dir}/queue.db", demo=False, admin_password=None)
    migrate(settings)
    db = get_database(settings)
    create_project(db, task, k=args.votes_per_frame)
    t0 = time.perf_counter()
    every = args.every or EVERY[task]
    imported = import_path(db, settings, task, store, every=every, adaptive=True)
    sim = simulate_annotators(db, task, users=args.annotators, accuracy=args.accuracy, seed=args.seed)
    t_label = time.perf_counter() - t0
    print(f"[{task}] {imported.episodes} episodes, {imported.frames} frames, {sim['votes']} simulated votes",
          flush=True)

    params: dict[str, Any] = {"project": task, "epochs": args.epochs, "data_efficiency": list(SIZES),
                              "noise_robustness": list(SIGMAS), "seed": args.seed,
                              "latency_runs": 200, **json.loads(args.train)}
    if args.image_size:
        params["image_size"] = args.image_size
    job_id = submit_job(db, settings, "train-cnn", params, owner_id=None, via="cli", enqueue=False)
    t0 = time.perf_counter()
    last = [0.0]

    def progress(fraction: float, message: str) -> None:
        if message and time.perf_counter() - last[0] > 10:
            last[0] = time.perf_counter()
            print(f"[{task}] {100 * fraction:5.1f}% {message}", flush=True)

    status = execute_job(db, settings, job_id, "bench", on_progress=progress)
    t_job = time.perf_counter() - t0
    job = service.get_job(db, job_id, log_after=None)
    if status != "succeeded":
        raise SystemExit(f"[{task}] job {job_id} {status}: {job['error']}")
    folder = settings.artifacts_dir / job["artifacts"][0]
    manifest = read_manifest(folder)
    m = manifest.metrics

    # the artifact again, through the loader the runtime uses: accuracy against the oracle's phases as well
    snap = load_snapshot(job["snapshot_id"], db, settings)
    test = [i for i, r in enumerate(snap.rows) if r.split == "test"]
    clf = load_artifact(folder)
    images = [snap.images[i] for i in test]
    pred = clf.predict(images).argmax(axis=1) if test else np.zeros(0, int)
    consensus = np.array([snap.class_index[snap.rows[i].label] for i in test])
    phase = np.array([snap.class_index.get(snap.rows[i].phase or "", -1) for i in test])
    has_phase = phase >= 0
    counts = {c: int(v) for c, v in snap.info.counts.items()}
    majority_oracle = max((float(np.mean(phase[has_phase] == k)) for k in set(phase[has_phase].tolist())),
                          default=None)
    # latency of a 32x32 frame (the paper's input size: no resize) and of a stored-size frame, 1 thread
    lat32 = latency(clf, np.zeros((32, 32, 3), np.uint8) + 128)
    lat_full = latency(clf, images[0]) if images else None
    cm = m["test"].get("confusion_matrix") or {}
    return {
        "task": task, "episodes": imported.episodes, "every": every, "frames": imported.frames, "votes": sim["votes"],
        "label_counts": counts, "splits": snap.info.splits, "snapshot": snap.info.id,
        "consensus_vs_oracle": float(np.mean([r.label == r.phase for r in snap.rows if r.phase])),
        "test_n": len(test),
        "accuracy_vs_consensus": m["test"]["accuracy"], "macro_f1": m["test"]["macro_f1"],
        "accuracy_vs_consensus_reloaded": float(np.mean(pred == consensus)) if test else None,
        "accuracy_vs_oracle": float(np.mean(pred[has_phase] == phase[has_phase])) if has_phase.any() else None,
        "majority_vs_consensus": m["baseline"]["accuracy"], "majority_label": m["baseline"]["label"],
        "majority_vs_oracle": majority_oracle,
        "agree_with_job_evaluation": bool(np.array_equal(pred, np.asarray(
            json.loads((folder / "predictions.json").read_text())["probs"]).argmax(axis=1))) if test else None,
        "per_class_recall": {c: v["recall"] for c, v in m["test"]["per_class"].items()},
        "confusion": cm,
        "latency_32px_ms": lat32, "latency_stored_ms": lat_full, "latency_job": m["latency"],
        "training": m["training"], "data_efficiency": m["data_efficiency"]["rows"],
        "noise_robustness": m["noise_robustness"]["rows"],
        "seconds": {"record": round(t_record, 1), "import_and_label": round(t_label, 1), "job": round(t_job, 1)},
        "image_size": manifest.preprocessing.get("image_size"),
    }


def latency(clf: Any, frame: np.ndarray, runs: int = 300) -> dict[str, float]:
    import torch

    torch.set_num_threads(1)
    for _ in range(20):
        clf.predict([frame])
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        clf.predict([frame])
        times.append((time.perf_counter() - t) * 1000)
    times.sort()
    return {"median_ms": round(statistics.median(times), 4), "p95_ms": round(times[int(0.95 * len(times)) - 1], 4),
            "input": f"{frame.shape[0]}x{frame.shape[1]}"}


def train_time_2000(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    """Seconds to train on 2,000 images (32x32 after preprocessing), a fixed number of epochs, 1 thread."""
    from classifiers.artifact import read_manifest
    from classifiers.training import LabelledFrames, train_classifier

    rng = np.random.default_rng(0)
    store = recorded("pusht", args.pusht_episodes, args.seed)
    from policy.episodes import EpisodeStore

    st = EpisodeStore.open(store)
    n = st.n_steps
    pick = rng.choice(n, size=2000, replace=n < 2000)
    img = st.array("img")
    phase = np.asarray(st.array("phase"))
    images = np.stack([np.asarray(img[int(i)]) for i in pick])
    labels = phase[pick].astype(np.int64)
    classes = list(st.phase_letters)
    split = np.array(["train"] * 2000)
    epochs = 10
    out = work / "time-2000"
    t0 = time.perf_counter()
    train_classifier(LabelledFrames(images, labels, split, classes, {c: "1:euler:ode" for c in classes}),
                     out, epochs=epochs,
                     latency_runs=5, image_size=args.image_size or 32)
    total = time.perf_counter() - t0
    tr = read_manifest(out).metrics["training"]
    return {"images": 2000, "epochs": epochs, "fit_seconds": tr["seconds"], "total_seconds": round(total, 2),
            "seconds_per_epoch": round(tr["seconds"] / epochs, 3),
            "projected_100_epochs_s": round(tr["seconds"] / epochs * 100, 1), "threads": 1}


def pct(x: Any) -> str:
    return "–" if x is None else f"{100 * x:.1f}%"


def markdown(results: list[dict[str, Any]], timing: dict[str, Any] | None, meta: dict[str, Any]) -> str:
    lines = [f"CNN difficulty classifier, {meta['when']} · {meta['threads']} thread(s) · `{meta['command']}`", "",
             "| task | episodes | frames | test frames | input | accuracy vs consensus | accuracy vs oracle | "
             "majority (consensus) | majority (oracle) | macro F1 | latency 32x32 (median / p95) | "
             "latency stored frame | epochs | job time |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        l32, lf = r["latency_32px_ms"], r["latency_stored_ms"] or {}
        lines.append(
            f"| {r['task']} | {r['episodes']} | {r['frames']} (every {r['every']}) | {r['test_n']} | {r['image_size']} px | "
            f"{pct(r['accuracy_vs_consensus'])} | {pct(r['accuracy_vs_oracle'])} | "
            f"{pct(r['majority_vs_consensus'])} ({r['majority_label']}) | {pct(r['majority_vs_oracle'])} | "
            f"{r['macro_f1']:.3f} | {l32['median_ms']:.3f} / {l32['p95_ms']:.3f} ms | "
            f"{lf.get('median_ms', float('nan')):.3f} ms ({lf.get('input', '–')}) | "
            f"{r['training']['epochs_run']} | {r['seconds']['job']:.0f} s |")
    lines += ["", "Labels: simulated annotators at "
              f"{meta['accuracy']:.0%} accuracy, {meta['votes_per_frame']} votes per frame; "
              + "; ".join(f"{r['task']}: consensus = oracle on {pct(r['consensus_vs_oracle'])} of frames, labels "
                          f"{r['label_counts']}" for r in results), ""]
    lines += ["**Data efficiency** (test accuracy against consensus, by training images; nested subsets)", "",
              "| task | " + " | ".join(str(s) for s in SIZES) + " |", "|---|" + "---|" * len(SIZES)]
    for r in results:
        by = {row["train_images"]: row for row in r["data_efficiency"]}
        cells = [pct(by[s]["accuracy"]) if by.get(s) and by[s]["accuracy"] is not None else "n/a" for s in SIZES]
        lines.append(f"| {r['task']} | " + " | ".join(cells) + " |")
    lines += ["", "**Noise robustness** (test accuracy with Gaussian noise on [0, 1] frames, seed 42)", "",
              "| task | " + " | ".join(f"σ={s:g}" for s in SIGMAS) + " |", "|---|" + "---|" * len(SIGMAS)]
    for r in results:
        cells = [f"{pct(row['accuracy'])} ({100 * row['delta']:+.1f})" if row["accuracy"] is not None else "–"
                 for row in r["noise_robustness"]]
        lines.append(f"| {r['task']} | " + " | ".join(cells) + " |")
    if timing:
        lines += ["", f"**Training time, 2,000 images** ({timing['threads']} thread, {timing['epochs']} epochs): "
                  f"{timing['fit_seconds']:.1f} s ({timing['seconds_per_epoch']:.2f} s an epoch, "
                  f"{timing['projected_100_epochs_s']:.0f} s for the paper's 100 epochs)."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default="pusht,lift")
    ap.add_argument("--pusht-episodes", type=int, default=200)
    ap.add_argument("--lift-episodes", type=int, default=8)
    ap.add_argument("--every", type=int, default=None,
                    help="label every n-th step (plus the adaptive picks); default Push-T 5, Lift 1")
    ap.add_argument("--annotators", type=int, default=5)
    ap.add_argument("--votes-per-frame", type=int, default=3)
    ap.add_argument("--accuracy", type=float, default=0.85)
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--image-size", type=int, default=None, help="default: the CNN's 32 px")
    ap.add_argument("--train", default="{}", help="more train-cnn parameters (TrainParams fields) as JSON, e.g. '{\"class_weighting\": false}'")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="6 Push-T / 3 Lift episodes, 15 epochs (a smoke run)")
    ap.add_argument("--no-timing", action="store_true", help="skip the 2,000-image training-time run")
    args = ap.parse_args()
    if args.quick:
        args.pusht_episodes, args.lift_episodes, args.epochs = 6, 3, 15
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch
    import torchvision.ops  # noqa: F401  (before MuJoCo: importing triton after OSMesa crashes, docs/jobs.md)

    torch.set_num_threads(args.threads)
    OUT.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="cnn-bench-", dir=OUT))
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    for t in tasks:  # every recording before any training: a task that cannot record fails in minutes, not hours
        recorded(t, episodes_of(t, args), args.seed)
    try:
        results = [run_task(t, args, work) for t in tasks]
        timing = None if args.no_timing else train_time_2000(args, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    meta = {"when": time.strftime("%Y-%m-%d"), "threads": args.threads, "accuracy": args.accuracy,
            "votes_per_frame": args.votes_per_frame, "command": "python bench/cnn.py " + " ".join(sys.argv[1:]),
            "torch": torch.__version__}
    (OUT / "cnn.json").write_text(json.dumps({"meta": meta, "tasks": results, "train_2000": timing}, indent=1) + "\n")
    md = markdown(results, timing, meta)
    (OUT / "cnn.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
