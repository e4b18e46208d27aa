"""Benchmark of the scripted experts and the recorder.

    .venv/bin/python bench/experts.py [--pusht-seeds 100] [--lift-seeds 20] [--can-seeds 20]

- success rate and episode length (steps until the first success state; 300 / 400 when it fails) of the
  Push-T expert over seeds 0..N-1, the Lift expert and the PickPlaceCan expert over seeds 0..M-1;
- variety of the Push-T expert: for each of 20 start states (seeds 0..19), 10 expert seeds choose their first
  push; reported: distinct first-contact edges of the T per state, distinct contact points per state, mean
  distance of the contact points from their mean (px, in the T's frame), and the entropy of the first-contact
  edge over all 100 Push-T episodes;
- cost of one render (Push-T: ours and gym-pusht's pygame drawing; Lift: the agentview camera) at 32, 96, 256;
- recording throughput (steps/s) of `policy.record.record`, without images and with images.

One process, one thread (OMP_NUM_THREADS=1). Writes bench/out/experts.json and bench/out/experts.md and prints
the table. Timings depend on the load of the (shared) machine: the JSON keeps the load average.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from policy.envs import make_env  # noqa: E402
from policy.experts import make_expert  # noqa: E402
from policy.experts.pusht_expert import PushTExpert  # noqa: E402
from policy.record import record, run_episode  # noqa: E402

OUT = Path(__file__).resolve().parent / "out"


def expert_success(task: str, seeds: int) -> dict[str, Any]:
    env = make_env(task)
    expert = make_expert(task, 0)
    lengths, ok, t0 = [], 0, time.perf_counter()
    failed = []
    for seed in range(seeds):
        _, info = run_episode(env, expert, seed, image_size=None, hold=1)
        done = info["success_step"] if info["success"] else env.max_steps
        lengths.append(done)
        ok += int(info["success"])
        if not info["success"]:
            failed.append(seed)
        print(f"  {task} seed {seed}: {'ok' if info['success'] else 'FAILED'} in {done} steps", flush=True)
    env.close()
    ok_lengths = [n for n, s in zip(lengths, range(seeds), strict=True) if s not in failed]
    return {
        "task": task,
        "seeds": f"0..{seeds - 1}",
        "episodes": seeds,
        "successes": ok,
        "success_rate": ok / seeds,
        "mean_length": float(np.mean(lengths)),
        "mean_length_successful": float(np.mean(ok_lengths)) if ok_lengths else None,
        "max_length_successful": int(max(ok_lengths)) if ok_lengths else None,
        "failed_seeds": failed,
        "seconds_per_episode": (time.perf_counter() - t0) / seeds,
    }


def pusht_variety(states: int = 20, expert_seeds: int = 10) -> dict[str, Any]:
    env = make_env("pusht")
    expert = PushTExpert(0)
    distinct_edges, distinct_points, spreads, all_edges = [], [], [], []
    for s in range(states):
        edges, points = [], []
        for k in range(expert_seeds):
            env.reset(s)
            expert.reset(10_000 + 100 * s + k)
            expert.act(env)
            assert expert.first_contact is not None
            edge, local = expert.first_contact
            edges.append(edge)
            points.append(local)
        pts = np.array(points)
        distinct_edges.append(len(set(edges)))
        distinct_points.append(len({tuple(np.round(p)) for p in pts}))
        spreads.append(float(np.linalg.norm(pts - pts.mean(0), axis=1).mean()))
        all_edges.extend(edges)
    counts = np.bincount(all_edges, minlength=8) / len(all_edges)
    entropy = -float(sum(p * math.log2(p) for p in counts if p > 0))
    return {
        "states": states,
        "expert_seeds_per_state": expert_seeds,
        "mean_distinct_edges_per_state": float(np.mean(distinct_edges)),
        "mean_distinct_points_per_state": float(np.mean(distinct_points)),
        "mean_contact_spread_px": float(np.mean(spreads)),
        "first_edge_entropy_bits": entropy,
        "first_edge_entropy_max_bits": 3.0,
        "first_edge_share": [round(float(c), 3) for c in counts],
    }


def render_cost() -> list[dict[str, Any]]:
    rows = []
    pusht = make_env("pusht")
    pusht.reset(0)
    lift = make_env("lift")
    lift.reset(0)
    for label, env, backend in (
        ("pusht (ours, OpenCV)", pusht, "fast"),
        ("pusht (gym-pusht pygame)", pusht, "pygame"),
        ("lift agentview", lift, None),
    ):
        if backend is not None:
            env.render_backend = backend
        row: dict[str, Any] = {"renderer": label}
        for size in (32, 96, 256):
            env.render(size)
            n = 200 if env is pusht else 20
            t0 = time.perf_counter()
            for _ in range(n):
                env.render(size)
            row[f"ms_{size}"] = (time.perf_counter() - t0) / n * 1000
        rows.append(row)
    pusht.render_backend = "fast"
    lift.close()
    return rows


def throughput() -> list[dict[str, Any]]:
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="bench-experts-"))
    try:
        for task, episodes, size in (
            ("pusht", 5, None),
            ("pusht", 5, 96),
            ("pusht", 5, 256),
            ("lift", 3, None),
            ("lift", 3, 96),
        ):
            out = tmp / f"{task}-{size}"
            summary = record(task, episodes, out, seed=500, image_size=size, progress=False)
            rows.append(
                {
                    "task": task,
                    "image_size": size or "none",
                    "episodes": episodes,
                    "steps": summary.steps,
                    "steps_per_s": summary.steps_per_second,
                }
            )
            shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows


def markdown(result: dict[str, Any]) -> str:
    lines = [
        "| expert | seeds | success | mean length (all) | mean length (successful) | s / episode |",
        "|---|---|---|---|---|---|",
    ]
    for r in result["experts"]:
        lines.append(
            f"| {r['task']} | {r['seeds']} | {r['successes']}/{r['episodes']} ({100 * r['success_rate']:.0f}%) "
            f"| {r['mean_length']:.1f} | {r['mean_length_successful']:.1f} | {r['seconds_per_episode']:.2f} |"
        )
    v = result["pusht_variety"]
    lines += [
        "",
        f"Push-T variety ({v['states']} start states x {v['expert_seeds_per_state']} expert seeds): "
        f"{v['mean_distinct_edges_per_state']:.2f} distinct first-contact edges and "
        f"{v['mean_distinct_points_per_state']:.1f} distinct contact points per state, contact spread "
        f"{v['mean_contact_spread_px']:.1f} px; first-contact edge entropy {v['first_edge_entropy_bits']:.2f} "
        f"of {v['first_edge_entropy_max_bits']:.0f} bits.",
        "",
        "| renderer | 32 px (ms) | 96 px (ms) | 256 px (ms) |",
        "|---|---|---|---|",
    ]
    for r in result["render"]:
        lines.append(f"| {r['renderer']} | {r['ms_32']:.2f} | {r['ms_96']:.2f} | {r['ms_256']:.2f} |")
    lines += ["", "| recording | image size | episodes | steps | steps/s |", "|---|---|---|---|---|"]
    for r in result["throughput"]:
        lines.append(
            f"| {r['task']} | {r['image_size']} | {r['episodes']} | {r['steps']} | {r['steps_per_s']:.0f} |"
        )
    lines += ["", f"Load average at the start: {result['load_average']} (2 shared cores), 1 thread."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pusht-seeds", type=int, default=100)
    ap.add_argument("--lift-seeds", type=int, default=20)
    ap.add_argument("--can-seeds", type=int, default=20)
    args = ap.parse_args()
    load = [round(x, 2) for x in os.getloadavg()]
    t0 = time.perf_counter()
    experts = [expert_success("pusht", args.pusht_seeds), expert_success("lift", args.lift_seeds)]
    if args.can_seeds > 0:
        experts.append(expert_success("can", args.can_seeds))
    result = {
        "experts": experts,
        "pusht_variety": pusht_variety(),
        "render": render_cost(),
        "throughput": throughput(),
        "load_average": load,
        "threads": 1,
        "seconds": time.perf_counter() - t0,
    }
    OUT.mkdir(parents=True, exist_ok=True)
    table = markdown(result)
    for name, text in (("experts.json", json.dumps(result, indent=2)), ("experts.md", table)):
        tmp = OUT / f".{name}.tmp"
        tmp.write_text(text)
        os.replace(tmp, OUT / name)
    print(table)


if __name__ == "__main__":
    main()
