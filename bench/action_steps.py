"""Success of a Push-T SIP checkpoint against its execution horizon (actions executed per policy call).

    .venv/bin/python bench/action_steps.py [--ckpt checkpoints/pusht_lowdim] [--action-steps 2,3,4,6,8]
                                           [--triples 5:euler:ode:euler,10:euler:ode] [--sample-seeds 0,1,2]

The policy predicts a chunk of `horizon` actions from its last observations and executes the first few
(Diffusion Policy's Push-T setting: 8 of 16) before it looks again; fewer means more calls and a policy
that reacts sooner. Each cell is a closed-loop evaluation (policy.evaluate) on env seeds 100000.. with one
batched call per control step, for every inference seed; the table gives the mean and spread across
inference seeds and a Wilson interval over the pooled episodes. Cells are cached in the JSON (--fresh
recomputes). Writes bench/out/action_steps.json and .md and prints the table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from app.core.files import write_text_atomic  # noqa: E402
from bench.common import add_eval_args  # noqa: E402
from policy.evaluate import evaluate, wilson_interval  # noqa: E402
from policy.modeling_sip import SIPPolicy  # noqa: E402
from policy.triple import Triple  # noqa: E402

OUT = Path(__file__).resolve().parent / "out"


def table(meta: dict, cells: list[dict]) -> str:
    lines = [
        f"Execution horizon: {meta['env']}, checkpoint `{meta['ckpt']}` (horizon {meta['horizon']}, trained with "
        f"{meta['trained_action_steps']} executed), {meta['episodes']} episodes per cell on seeds {meta['seed']}.."
        f"{meta['seed'] + meta['episodes'] - 1}, inference seeds {meta['sample_seeds']}, {meta['threads']} torch "
        f"thread(s), {meta['vector']} envs per batched call.",
        "",
        "| Triple | Actions per call | Success (mean ± sd over inference seeds) | 95% CI (pooled) "
        "| Mean max coverage | Calls / episode | Policy s / episode |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    groups: dict[tuple[str, int], list[dict]] = {}
    for c in cells:
        groups.setdefault((c["triple"], c["action_steps"]), []).append(c)
    best = max(statistics.mean(x["success_rate"] for x in g) for g in groups.values())
    for (triple, n), g in sorted(groups.items()):
        rates = [x["success_rate"] for x in g]
        k = sum(x["n_success"] for x in g)
        total = sum(x["episodes"] for x in g)
        lo, hi = wilson_interval(k, total)
        mean = statistics.mean(rates)
        sd = statistics.stdev(rates) if len(rates) > 1 else 0.0
        mark = "**" if mean == best else ""
        lines.append(
            f"| {triple} | {n} | {mark}{mean:.1%} ± {sd:.1%}{mark} | {lo:.0%}-{hi:.0%} | "
            f"{statistics.mean(x['mean_max_coverage'] for x in g):.3f} | "
            f"{statistics.mean(x['calls_per_episode'] for x in g):.1f} | "
            f"{statistics.mean(x['policy_s_per_episode'] for x in g):.3f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_eval_args(ap, vector=25)
    ap.add_argument("--action-steps", default="2,3,4,6,8")
    ap.add_argument("--triples", default="5:euler:ode:euler,10:euler:ode")
    ap.add_argument("--sample-seeds", default="0,1,2")
    ap.add_argument("--name", default="action_steps", help="output file stem under bench/out/")
    ap.add_argument("--fresh", action="store_true", help="ignore cached cells")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    try:
        ns = [int(s) for s in args.action_steps.split(",")]
        triples = [Triple.parse(t) for t in args.triples.split(",")]
        seeds = [int(s) for s in args.sample_seeds.split(",")]
    except ValueError as exc:
        sys.exit(f"bad list argument: {exc}")
    policy = SIPPolicy.from_pretrained(args.ckpt)
    OUT.mkdir(parents=True, exist_ok=True)
    json_path, md_path = OUT / f"{args.name}.json", OUT / f"{args.name}.md"
    meta = {"env": args.env, "ckpt": args.ckpt, "horizon": policy.config.horizon,
            "trained_action_steps": policy.config.n_action_steps, "episodes": args.episodes, "seed": args.seed,
            "sample_seeds": seeds, "threads": args.threads, "vector": min(args.vector, args.episodes)}
    cells: list[dict] = []
    if json_path.exists() and not args.fresh:
        old = json.loads(json_path.read_text())
        same = ("env", "ckpt", "episodes", "seed", "vector")
        if all(old.get("meta", {}).get(k) == meta[k] for k in same):
            cells = old["cells"]
    done = {(c["triple"], c["action_steps"], c["sample_seed"]) for c in cells}
    todo = [(t, n, s) for t in triples for n in ns for s in seeds if (str(t), n, s) not in done]
    t0 = time.perf_counter()
    for i, (triple, n, s) in enumerate(todo):
        try:
            r = evaluate(policy, args.env, episodes=args.episodes, seed=args.seed, triple=triple,
                         vector=args.vector, sample_seed=s, action_steps=n)
        except ValueError as exc:
            sys.exit(str(exc))
        eps = r["per_episode"]
        cells.append({"triple": str(triple), "action_steps": n, "sample_seed": s, "success_rate": r["success_rate"],
                      "n_success": r["n_success"], "episodes": r["episodes"],
                      "mean_max_coverage": r["mean_max_coverage"],
                      "calls_per_episode": statistics.mean(e["calls"] for e in eps),
                      "policy_s_per_episode": statistics.mean(e["policy_wall_s"] for e in eps)})
        write_text_atomic(json_path, json.dumps({"meta": meta, "cells": cells}, indent=1) + "\n")
        print(f"[{i + 1}/{len(todo)}] {triple} x {n} actions, inference seed {s}: success "
              f"{r['success_rate']:.2f}, cov {r['mean_max_coverage']:.3f}, {time.perf_counter() - t0:.0f} s",
              flush=True)
    keep = {(str(t), n, s) for t in triples for n in ns for s in seeds}
    md = table(meta, [c for c in cells if (c["triple"], c["action_steps"], c["sample_seed"]) in keep])
    write_text_atomic(md_path, md)
    print(md)
    print(f"wrote {json_path}, {md_path}")


if __name__ == "__main__":
    main()
