"""Active learning against random-order labelling: votes needed for the CNN to reach full-labelling accuracy.

    .venv/bin/python bench/active_learning.py [--tasks lift,pusht] [--seeds 0] [--retrain-every 20]
                                              [--epochs 10] [--annotators 3] [--accuracy 0.85]
                                              [--orders uncertainty,disagreement] [--committee 3]
                                              [--every N] [--pool-episodes N] [--test-episodes N] [--quick]

For each task: scripted-expert episodes (policy.record, cached under bench/out/cache/) for the labelling pool and,
from other seeds, for a held-out test set (oracle phases). The pool is imported into a project (k = 3) of a
temporary data dir (SQLite); simulated annotators (app.services.simulate: 85 % accurate, neighbouring-phase
confusions) label it through the studio's queue, one order per run:

- random: the queue's uncertainty order over random scores, so frames come in a random order (each frame gets its
  k votes before the next one starts, as in the active-learning order);
- uncertainty: the same random scores until the first retrain, then the active-learning loop of the studio: every
  N new consensus labels a train-cnn job on a fresh snapshot (app.jobs.active_learning.start_retrain), its artifact
  attached as the suggester and every frame's suggestion recomputed, so the queue serves the least confident frames;
- disagreement: the same loop with the project's committee set (`--committee` CNNs per retrain, the added ones on
  bootstrap samples), so the queue serves the frames the committee disagrees on most (query by committee).

Every order trains the same CNN on the same schedule (every N consensus labels; for the disagreement order the
committee's first network, which trains on the whole snapshot like the others' only one) and evaluates it on the
test set against the oracle. The target is the random order's accuracy once every frame is labelled; reported per
active-learning order: the votes it needed to reach it (and within 1 and 2 points of it; the run stops at the
target), against the votes random order needed and the votes of labelling every frame, and the spread of the
target itself over training seeds (the CNN retrained on the same full labels). Writes bench/out/NAME.json and .md
(--name, default active_learning). Sized for a shared 2-core machine: by default a few hundred frames, a 10-epoch
CNN, one thread; --every, --pool-episodes and --test-episodes set other sizes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

OUT = Path(__file__).resolve().parent / "out"
EVERY = {"pusht": 20, "lift": 2}  # a few hundred frames: Push-T 146 of 2,488 steps, Lift 108 of 209
POOL = {"pusht": (16, 0), "lift": (5, 0)}  # (episodes, seed) of the labelling pool
TEST = {"pusht": (6, 1000), "lift": (2, 1000)}  # of the held-out test set
K = 3
ACTIVE = ("uncertainty", "disagreement")  # the studio's orders this compares with random ("margin" is left out)


def recorded(task: str, episodes: int, seed: int) -> Path:
    from policy.record import record

    cache = OUT / "cache" / f"al-{task}-{episodes}-seed{seed}"
    if not cache.exists():
        cache.parent.mkdir(parents=True, exist_ok=True)
        record(task, episodes, cache, seed=seed, image_size=96 if task == "pusht" else 84, progress=False)
    return cache


def sizes(task: str, args: argparse.Namespace) -> tuple[tuple[int, int], tuple[int, int], int]:
    """(pool episodes, seed), (test episodes, seed) and the sampling step of a task: the defaults above unless the
    command line sets them."""
    pool, test = POOL[task], TEST[task]
    return ((args.pool_episodes or pool[0], pool[1]), (args.test_episodes or test[0], test[1]),
            args.every or EVERY[task])


def test_set(store_dir: Path, every: int) -> tuple[list[np.ndarray], list[str]]:
    from policy.episodes import EpisodeStore

    store = EpisodeStore.open(store_dir)
    letters = store.attrs["phase_letters"]
    phase = np.asarray(store.array("phase"))
    images, labels = [], []
    for e in range(store.n_episodes):
        sl = store.episode_slice(e)
        for t in range(0, sl.stop - sl.start, every):
            images.append(np.asarray(store.frame(e, t)))
            labels.append(letters[int(phase[sl.start + t])])
    return images, labels


def pool_letters(*stores: Path) -> list[str]:
    from policy.episodes import EpisodeStore

    seen: set[str] = set()
    order = ""
    for path in stores:
        store = EpisodeStore.open(path)
        order = store.attrs["phase_letters"]
        seen |= {order[int(i)] for i in np.unique(np.asarray(store.array("phase")))}
    return [x for x in order if x in seen]


class Run:
    """One labelling run of one order: a data dir, a project, simulated annotators, the retrain schedule."""

    def __init__(self, task: str, order: str, seed: int, args: argparse.Namespace, work: Path, letters: list[str]):
        from app.core.config import Settings
        from app.core.db import get_database, migrate
        from app.services.imports import import_path
        from app.services.projects import create_project

        self.task, self.order, self.seed, self.args = task, order, seed, args
        data_dir = work / f"{task}-{order}-{seed}"
        self.settings = dataclasses.replace(
            Settings.from_env(), data_dir=data_dir, database_url=f"sqlite:///{data_dir}/dasip.db",
            queue_url=f"sqlite:///{data_dir}/queue.db", demo=False, admin_password=None)
        migrate(self.settings)
        self.db = get_database(self.settings)
        create_project(self.db, task, k=K, labels=[{"letter": x} for x in letters])
        import_path(self.db, self.settings, task, recorded(task, *sizes(task, args)[0]), every=sizes(task, args)[2],
                    adaptive=False)
        self._random_scores()

    def _random_scores(self) -> None:
        """Suggestions with random scores (uncertainty and disagreement alike) and an active-learning order: a
        random frame order through the queue until the first retrain replaces them."""
        from sqlmodel import select

        from app.models import Frame, Suggestion
        from app.services import suggestions
        from app.services.projects import get_project

        rng = random.Random(self.seed)
        committee = self.args.committee if self.order == "disagreement" else 1
        # the order first: choosing one rewrites the stored uncertainty from the confidence (suggestions._reorder)
        suggestions.update_suggester(self.db, self.settings, self.task, None, retrain_epochs=self.args.epochs,
                                     queue_order="disagreement" if self.order == "disagreement" else "uncertainty",
                                     committee=committee)
        with self.db.write() as session:
            project = get_project(session, self.task)
            self.project_id = int(project.id)
            ids = session.exec(select(Frame.id).where(Frame.project_id == project.id)).all()
            for fid in ids:
                r = rng.random()  # every measure agrees: 1 - confidence = 1 - margin = disagreement = r
                session.add(Suggestion(frame_id=fid, source="artifact", project_id=project.id, label="?",
                                       confidence=1.0 - r, margin=1.0 - r, uncertainty=r, disagreement=r, probs={}))
        self.n_frames = len(ids)

    def label_until(self, target: int, sims: list[Any], ctx: dict[int, Any], letters: list[str],
                    order_rng: random.Random) -> int:
        """Simulated votes through the queue until `target` consensus labels (or nothing is left); votes cast.
        Each vote leases the annotator's next frame in the same transaction (the labelling page's round trip)."""
        from app.services import queue, simulate, suggestions

        cast = 0
        held: dict[int, Any] = {}
        while True:
            with self.db.read() as session:
                if suggestions.resolved_count(session, self.project_id) >= target:
                    return cast
            order_rng.shuffle(sims)
            moved = False
            for user in sims:
                frame = held.get(user.id) or queue.next_frame(self.db, user.id, self.task)
                if frame is None:
                    continue
                label = simulate.answer(user, ctx[frame["id"]], letters, "neighbour")
                _result, held[user.id] = queue.vote_then_next(self.db, user.id, frame["id"], label)
                cast += 1
                moved = True
            if not moved:
                return cast

    def retrain(self, test_images: list[np.ndarray], test_labels: list[str]) -> float:
        """A train-cnn job on the current consensus labels (run here), its test accuracy; for an active-learning
        order its artifact becomes the suggester and the suggestions are recomputed (the studio's loop)."""
        from app.jobs import active_learning
        from app.services import suggestions

        job_id = active_learning.start_retrain(self.db, self.settings, self.task, owner_id=None)
        art, acc = self._run_and_score(int(job_id), test_images, test_labels)
        suggestions.set_state(self.db, self.project_id, retrain_job_id=None)
        if self.order in ACTIVE:
            suggestions.set_state(self.db, self.project_id, artifact_id=art.id)
            suggestions.compute_suggestions(self.db, self.settings, self.task, art.id)
        return acc


    def _run_and_score(self, job_id: int, test_images: list[np.ndarray], test_labels: list[str]) -> tuple[Any, float]:
        """Run a train-cnn job here; its artifact row and the artifact's accuracy on the test set."""
        from sqlmodel import select

        from app.jobs.executor import execute_job
        from app.models import Artifact
        from classifiers.artifact import load_artifact

        status = execute_job(self.db, self.settings, job_id, "bench")
        if status != "succeeded":
            raise SystemExit(f"[{self.task}/{self.order}] train-cnn job {job_id} {status}")
        with self.db.read() as session:
            art = session.exec(select(Artifact).where(Artifact.job_id == job_id)).one()
        clf = load_artifact(self.settings.data_dir / art.path)
        pred = clf.predict(test_images).argmax(axis=1)
        return art, float(np.mean([clf.classes[p] == y for p, y in zip(pred, test_labels, strict=True)]))

    def seed_spread(self, test_images: list[np.ndarray], test_labels: list[str], seeds: list[int]) -> list[float]:
        """The test accuracy of the CNN trained on the same consensus labels with other training seeds (the
        retrain's parameters otherwise): how far the training's own noise moves one accuracy."""
        from app.jobs.submit import submit_job
        from app.services import suggestions
        from app.services.projects import get_project

        with self.db.read() as session:
            mapping = suggestions.retrain_mapping(get_project(session, self.task))
        out = []
        for s in seeds:
            params = {"project": self.task, "epochs": self.args.epochs, "patience": 10, "labels": "soft", "seed": s,
                      "mapping": mapping, "latency_runs": 20}
            job_id = submit_job(self.db, self.settings, "train-cnn", params, owner_id=None, via="cli")
            out.append(round(self._run_and_score(job_id, test_images, test_labels)[1], 4))
        return out


def run_order(task: str, order: str, seed: int, args: argparse.Namespace, work: Path,
              test: tuple[list[np.ndarray], list[str]], letters: list[str], stop_at: float | None = None,
              ) -> dict[str, Any]:
    """One labelling run; `stop_at`: stop once the CNN reaches this accuracy (an active-learning order stops at
    the random order's final accuracy: the votes after that point cannot change the result)."""
    from app.services import simulate

    t0 = time.perf_counter()
    run = Run(task, order, seed, args, work, letters)
    sims = simulate.simulated_users(run.db, args.annotators, args.accuracy, seed)
    ctx = simulate._context(run.db, run.project_id)
    order_rng = random.Random(seed + 1)
    curve: list[dict[str, Any]] = []
    votes = labels = 0
    while labels < run.n_frames:
        votes += run.label_until(labels + args.retrain_every, sims, ctx, letters, order_rng)
        with run.db.read() as session:
            from app.services.suggestions import resolved_count

            now = resolved_count(session, run.project_id)
        if now == labels:  # nothing left that can resolve (frames in review)
            break
        labels = now
        acc = run.retrain(*test)
        curve.append({"votes": votes, "labels": labels, "accuracy": round(acc, 4)})
        print(f"[{task}/{order}/seed {seed}] {votes} votes, {labels} labels: accuracy {acc:.3f}", flush=True)
        if stop_at is not None and acc >= stop_at - 1e-9:
            break
    out = {"order": order, "seed": seed, "frames": run.n_frames, "curve": curve}
    if order == "random" and args.spread_seeds:  # every frame labelled: the target's own spread
        out["target_spread"] = run.seed_spread(*test, list(range(1, args.spread_seeds + 1)))
        print(f"[{task}/random/seed {seed}] all labels, training seeds 0, 1, ...: accuracy "
              f"{[curve[-1]['accuracy'], *out['target_spread']]}", flush=True)
    return {**out, "seconds": round(time.perf_counter() - t0, 1)}


def first_reaching(curve: list[dict[str, Any]], target: float) -> int | None:
    return next((p["votes"] for p in curve if p["accuracy"] >= target - 1e-9), None)


def summarize(task: str, seed: int, random_run: dict[str, Any], runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The votes each order needed to reach the random order's final accuracy (and within 1 and 2 points of it),
    and their share of the votes for every frame."""
    target = random_run["curve"][-1]["accuracy"]
    full = random_run["curve"][-1]["votes"]
    out: dict[str, Any] = {"task": task, "seed": seed, "frames": random_run["frames"], "target": target,
                           "votes_all_frames": full}
    if random_run.get("target_spread"):
        accs = [target, *random_run["target_spread"]]
        out["target_seeds"] = {"n": len(accs), "mean": round(float(np.mean(accs)), 4),
                               "sd": round(float(np.std(accs, ddof=1)), 4), "min": min(accs), "max": max(accs)}
    for name, tol in (("", 0.0), ("_1pt", 0.01), ("_2pt", 0.02)):
        out[f"random_votes{name}"] = first_reaching(random_run["curve"], target - tol)
        for order, run in runs.items():
            a = first_reaching(run["curve"], target - tol)
            out[f"{order}_votes{name}"] = a
            out[f"{order}_ratio{name}"] = round(a / full, 3) if a is not None else None
    return out


def markdown(rows: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        f"Active learning vs random order ({meta['when']}; `{meta['command']}`; {meta['annotators']} simulated "
        f"annotators at {meta['accuracy']:.0%}, k = {K}; CNN {meta['epochs']} epochs, retrained every "
        f"{meta['retrain_every']} consensus labels; committee of {meta['committee']} for the disagreement order; "
        f"{meta['threads']} thread; load average {meta['load']}).",
        "",
        "| task | seed | frames | target acc (random, all frames) | votes, all frames | random: votes to target | "
        "order | votes to target | share | within 1 pt | within 2 pt |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def v(x: Any) -> str:
        return "not reached" if x is None else str(x)

    def share(x: Any) -> str:
        return "–" if x is None else f"{x:.0%}"

    spreads = [f"{r['task']} seed {r['seed']}: {r['target_seeds']['mean']:.3f} ± {r['target_seeds']['sd']:.3f} "
               f"({r['target_seeds']['min']:.3f}–{r['target_seeds']['max']:.3f})" for r in rows if "target_seeds" in r]
    for r in rows:
        for order in meta["orders"]:
            if f"{order}_votes" not in r:
                continue
            lines.append(
                f"| {r['task']} | {r['seed']} | {r['frames']} | {r['target']:.3f} | {r['votes_all_frames']} | "
                f"{v(r['random_votes'])} | {order} | {v(r[f'{order}_votes'])} | {share(r[f'{order}_ratio'])} | "
                f"{v(r[f'{order}_votes_1pt'])} ({share(r[f'{order}_ratio_1pt'])}) | "
                f"{v(r[f'{order}_votes_2pt'])} ({share(r[f'{order}_ratio_2pt'])}) |")
    if spreads:
        n = next(r["target_seeds"]["n"] for r in rows if "target_seeds" in r)
        lines += ["", f"The target's own spread: the CNN trained on the same full random-order labels with {n} "
                  "training seeds, test accuracy mean ± sd (min–max): " + "; ".join(spreads) + "."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default="lift,pusht")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--retrain-every", type=int, default=20)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--annotators", type=int, default=3)
    ap.add_argument("--accuracy", type=float, default=0.85)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--orders", default=",".join(ACTIVE), help="active-learning orders to compare with random")
    ap.add_argument("--committee", type=int, default=3, help="CNNs per retrain for the disagreement order")
    ap.add_argument("--name", default="active_learning", help="bench/out/NAME.json and .md")
    ap.add_argument("--every", type=int, help="label every N-th step (default: Push-T 20, Lift 2)")
    ap.add_argument("--pool-episodes", type=int, help="episodes of the labelling pool (default: Push-T 16, Lift 5)")
    ap.add_argument("--test-episodes", type=int, help="held-out test episodes (default: Push-T 6, Lift 2)")
    ap.add_argument("--spread-seeds", type=int, default=4,
                    help="retrain the random order's final CNN with this many other training seeds (the target's "
                         "spread; 0: skip)")
    ap.add_argument("--quick", action="store_true", help="Lift only, 3 epochs, retrain every 40 (a smoke run)")
    args = ap.parse_args()
    orders = [o.strip() for o in args.orders.split(",") if o.strip()]
    if not orders or set(orders) - set(ACTIVE):
        ap.error(f"--orders: a comma-separated list of {', '.join(ACTIVE)}")
    if not 2 <= args.committee <= 5:
        ap.error("--committee: from 2 to 5 CNNs (the studio's range for a committee)")
    if args.quick:
        args.tasks, args.seeds, args.epochs, args.retrain_every = "lift", "0", 3, 40
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch
    import torchvision.ops  # noqa: F401  (before MuJoCo: importing triton after OSMesa crashes, docs/jobs.md)

    torch.set_num_threads(args.threads)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    OUT.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="al-bench-", dir=OUT))
    runs: list[dict[str, Any]] = []
    rows: list[dict[str, Any]] = []
    meta = {"when": time.strftime("%Y-%m-%d"), "command": "python bench/active_learning.py " + " ".join(sys.argv[1:]),
            "threads": args.threads, "epochs": args.epochs, "retrain_every": args.retrain_every,
            "annotators": args.annotators, "accuracy": args.accuracy, "torch": torch.__version__,
            "orders": orders, "committee": args.committee, "name": args.name}
    try:
        for task in tasks:
            (pool_size, test_size, every) = sizes(task, args)
            pool, test_dir = recorded(task, *pool_size), recorded(task, *test_size)
            letters = pool_letters(pool, test_dir)
            test = test_set(test_dir, every)
            for seed in seeds:
                base = run_order(task, "random", seed, args, work, test, letters)
                target = base["curve"][-1]["accuracy"]
                active: dict[str, dict[str, Any]] = {}
                for order in orders:
                    active[order] = run_order(task, order, seed, args, work, test, letters, stop_at=target)
                    partial = [r for r in rows if (r["task"], r["seed"]) != (task, seed)]
                    rows[:] = [*partial, summarize(task, seed, base, active)]
                    # after each run: a benchmark cut short keeps what it measured
                    write(meta, rows, [*runs, {"task": task, "test_frames": len(test[0]), "random": base, **active}])
                runs.append({"task": task, "test_frames": len(test[0]), "random": base, **active})
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(write(meta, rows, runs))


def write(meta: dict[str, Any], rows: list[dict[str, Any]], runs: list[dict[str, Any]]) -> str:
    meta = {**meta, "load": round(os.getloadavg()[0], 1)}
    name = meta["name"]
    tmp = OUT / f"{name}.json.tmp-w"
    tmp.write_text(json.dumps({"meta": meta, "summary": rows, "runs": runs}, indent=1) + "\n")
    tmp.replace(OUT / f"{name}.json")
    md = markdown(rows, meta)
    tmp = OUT / f"{name}.md.tmp-w"
    tmp.write_text(md)
    tmp.replace(OUT / f"{name}.md")
    return md


if __name__ == "__main__":
    main()
