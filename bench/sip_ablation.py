"""Success and compute of a trained Push-T SIP checkpoint over steps x solver x ODE/SDE x last step.

    .venv/bin/python bench/sip_ablation.py [--ckpt checkpoints/pusht_lowdim] [--episodes 50] [--quick]

Grid (the issue's): steps {1, 5, 10, 25, 50, 100} x {Euler ODE, Heun ODE, Euler SDE, Heun SDE} x last step
{none, euler, tweedie}; each cell is a closed-loop evaluation on env seeds 100000.. with all episodes stepped
together (one batched policy call per control step). Results are cached per cell in the JSON, so an
interrupted run continues where it stopped (--fresh to start over). Writes bench/out/sip_ablation.json,
bench/out/sip_ablation.md (a table shaped like the paper's appendix tables, plus compute columns) and
bench/out/sip_ablation.png (success vs NFE per call), and prints the table. A label -> triple mapping is
chosen from this table by hand, or the calibration searches its grid.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from bench.common import add_eval_args  # noqa: E402
from policy.evaluate import evaluate  # noqa: E402
from policy.modeling_sip import SIPPolicy  # noqa: E402
from policy.triple import Triple  # noqa: E402
from policy.vocab import LAST_STEPS  # noqa: E402

OUT = Path(__file__).resolve().parent / "out"
STEPS = (1, 5, 10, 25, 50, 100)
METHODS = (("euler", "ode"), ("heun", "ode"), ("euler", "sde"), ("heun", "sde"))
LASTS = LAST_STEPS


def _write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def table(meta: dict, cells: list[dict]) -> str:
    interp = meta["interpolant"].upper() if meta["interpolant"] != "linear" else "Linear"
    lines = [
        f"SIP ablation: {meta['env']}, checkpoint `{meta['ckpt']}` ({meta['interpolant']} / {meta['target']}, "
        f"{meta['parameters']:,} parameters), {meta['episodes']} episodes per row on seeds {meta['seed']}.."
        f"{meta['seed'] + meta['episodes'] - 1}, sampler seed {meta['sample_seed']}, {meta['threads']} torch "
        f"thread(s), batch of {meta['vector']} envs per policy call, SDE diffusion {meta['diffusion']}.",
        "",
        "| Interpolation | # Steps | ODE / SDE | Approximator | Final Step | Success Rate | 95% CI | Mean max coverage "
        "| NFE / call | ms / call (median) | ms / call (p95) | NFE / episode (median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    order = {m: i for i, m in enumerate(METHODS)}
    for c in sorted(cells, key=lambda c: (order[(c["solver"], c["mode"])], LASTS.index(c["last"]), c["steps"])):
        r = c["result"]
        best = "**" if c["success_rate"] == max(x["success_rate"] for x in cells) else ""
        last = {"none": "-", "euler": "Euler", "tweedie": "Tweedie"}[c["last"]]
        lines.append(
            f"| {interp} | {c['steps']} | {c['mode'].upper()} | {c['solver'].capitalize()} | {last} | "
            f"{best}{c['success_rate']:.3f}{best} | {r['success_ci95'][0]:.2f}-{r['success_ci95'][1]:.2f} | "
            f"{r['mean_max_coverage']:.3f} | {r['triple_nfe']} | {r['per_call']['wall_ms_median']:.1f} | "
            f"{r['per_call']['wall_ms_p95']:.1f} | {r['per_episode_totals']['nfe_median']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def plot(cells: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    markers = {"none": "o", "euler": "s", "tweedie": "^"}
    for solver, mode in METHODS:
        for last in LASTS:
            pts = sorted((c["result"]["triple_nfe"], c["success_rate"]) for c in cells
                         if (c["solver"], c["mode"], c["last"]) == (solver, mode, last))
            if pts:
                xs, ys = zip(*pts, strict=True)
                ax.plot(xs, ys, marker=markers[last], ms=4, lw=1,
                        ls="-" if mode == "ode" else "--", label=f"{solver} {mode} last={last}")
    ax.set_xscale("log")
    ax.set_xlabel("NFE per policy call")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_eval_args(ap, vector=50)
    ap.add_argument("--steps", default=",".join(map(str, STEPS)))
    ap.add_argument("--methods", default=",".join(f"{s}:{m}" for s, m in METHODS), help="solver:mode list")
    ap.add_argument("--last", default=",".join(LASTS))
    ap.add_argument("--sample-seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="10 episodes, steps 1,10,100, last none/tweedie")
    ap.add_argument("--name", default="sip_ablation", help="output file stem under bench/out/")
    ap.add_argument("--fresh", action="store_true", help="ignore cached cells")
    args = ap.parse_args()
    if args.quick:
        args.episodes, args.steps, args.last = min(args.episodes, 10), "1,10,100", "none,tweedie"
    torch.set_num_threads(args.threads)
    steps = [int(s) for s in args.steps.split(",")]
    methods = [tuple(m.split(":")) for m in args.methods.split(",")]
    lasts = args.last.split(",")
    policy = SIPPolicy.from_pretrained(args.ckpt)
    OUT.mkdir(parents=True, exist_ok=True)
    json_path, md_path, png_path = (OUT / f"{args.name}.{ext}" for ext in ("json", "md", "png"))
    meta = {"env": args.env, "ckpt": args.ckpt, "interpolant": policy.config.interpolant,
            "target": policy.config.target, "parameters": policy.num_parameters(), "episodes": args.episodes,
            "seed": args.seed, "sample_seed": args.sample_seed, "threads": args.threads,
            "vector": min(args.vector, args.episodes),
            "diffusion": f"{policy.config.diffusion}:{policy.config.diffusion_scale:g}",
            # cells cached by an earlier SDE scheme (explicit Euler-Maruyama / SiT Heun) are not reused
            "sde_step": "exponential"}
    cells: list[dict] = []
    if json_path.exists() and not args.fresh:
        old = json.loads(json_path.read_text())
        if {k: v for k, v in old.get("meta", {}).items() if k != "threads"} == {
                k: v for k, v in meta.items() if k != "threads"}:
            cells = old["cells"]
    done = {c["triple"] for c in cells}
    todo = [Triple(n, s, m, last) for (s, m) in methods for last in lasts for n in steps]
    t0 = time.perf_counter()
    for i, triple in enumerate(todo):
        if str(triple) in done:
            continue
        r = evaluate(policy, args.env, episodes=args.episodes, seed=args.seed, triple=triple,
                     vector=args.vector, sample_seed=args.sample_seed)
        r.pop("per_episode")
        cells.append({"triple": str(triple), "steps": triple.steps, "solver": triple.solver, "mode": triple.mode,
                      "last": triple.last, "success_rate": r["success_rate"], "result": r})
        _write(json_path, json.dumps({"meta": meta, "cells": cells}, indent=1) + "\n")
        print(f"[{i + 1}/{len(todo)}] {triple}: success {r['success_rate']:.2f}, "
              f"cov {r['mean_max_coverage']:.3f}, {r['per_call']['wall_ms_median']:.1f} ms/call, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    md = table(meta, cells)
    _write(md_path, md)
    plot(cells, png_path, f"{args.env} {meta['interpolant']}/{meta['target']}: success vs NFE "
                          f"({args.episodes} episodes per point)")
    print(md)
    print(f"wrote {json_path}, {md_path}, {png_path}")


if __name__ == "__main__":
    main()
