"""DASIP against the fixed-budget frontier: adaptive vs max vs the cheapest uniform budget, paired.

    .venv/bin/python bench/frontier.py [--env pusht] [--ckpt checkpoints/pusht_lowdim_v2]
        [--classifier checkpoints/pusht_cnn] [--mapping I=1:euler:ode:euler,N=...] [--episodes 150]
        [--seed 500000] [--sample-seeds 0,1] [--vector 50] [--threads 1] [--name frontier_pusht]

One rollout run with the modes max, frontier (every triple of policy.runtime.FRONTIER_GRID), adaptive (the
classifier with the given mapping) and random labels (the classifier's label histogram, the same NFE) on env
seeds `--seed ..` x inference seeds: every mode runs the same episodes, so every comparison is paired. The
default seeds 500000.. play no part in choosing anything here (calibrations use 300000.., the test rollouts
100000.., DAgger 200000..), and the default mapping is the one calibrated on the validation seeds 300000..
(docs/results.md). Writes bench/out/<name>.json (the full result) and bench/out/<name>.md (tables, goals).

Goals (the frontier issue): adaptive within 2 points of max with the paired interval's lower end above -4;
adaptive's NFE per episode at most half the frontier's; compute (policy + classifier + its frames) at least
5x less than max; adaptive ahead of random labels at the same NFE with McNemar p < 0.05.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.dasip import OUT, load_spec, log, progress_printer, write_text  # noqa: E402
from policy.runtime import (  # noqa: E402
    ClassifierSpec,
    RolloutConfig,
    frontier_table,
    run_rollouts,
    success_table,
    time_table,
)
from policy.triple import parse_mapping  # noqa: E402

# Calibrated for pusht_lowdim_v2 + pusht_cnn on the validation seeds 300000.. (docs/results.md).
CALIBRATED = {"pusht": "I=1:euler:ode:euler,N=5:euler:ode:none,C=25:euler:ode:euler,E=5:euler:ode:euler"}
DEFAULTS = {"pusht": ("checkpoints/pusht_lowdim_v2", "checkpoints/pusht_cnn", 96),
            "lift": ("checkpoints/lift_lowdim", "checkpoints/lift_cnn", 84)}
MAX_TRIPLE = "100:heun:sde:tweedie"


def parse_mapping_arg(text: str) -> dict[str, str]:
    """'I=1:euler:ode:euler,N=...' or a JSON object -> {label: triple} (checked by policy.triple)."""
    text = text.strip()
    raw = json.loads(text) if text.startswith("{") else dict(p.split("=", 1) for p in text.split(",") if p)
    return {k: str(v) for k, v in parse_mapping(raw).items()}


def goals(result: dict[str, Any], name: str) -> list[str]:
    summ = result["summary"]
    modes, front = summ["modes"], summ["frontier"]
    a = modes.get(name)
    if a is None or front is None:
        return ["(goals need max, the frontier and adaptive in the run)"]
    vs_max = a["success_vs_max_paired"]
    lo = vs_max["ci95_points"][0]
    diff = round(vs_max["diff_points"], 6)  # whole-episode differences, free of float noise at the boundary
    vf = a["vs_frontier"]
    lines = [
        f"- success: adaptive {100 * a['success_rate']:.1f}% vs max {100 * modes['max']['success_rate']:.1f}%, "
        f"{diff:+.1f} points, paired 95% CI {lo:+.1f} to {vs_max['ci95_points'][1]:+.1f} (goal: >= -2 and the "
        f"lower end above -4): {'met' if diff >= -2 and lo > -4 else 'NOT met'}",
        f"- NFE per episode: adaptive {a['nfe_per_episode']:.0f} vs the frontier ({modes[front['mode']]['title']}) "
        f"{front['nfe_per_episode']:.0f}: {vf['nfe_per_episode']:.2f}x less (goal >= 2x): "
        f"{'met' if vf['nfe_per_episode'] >= 2 else 'NOT met'}",
        f"- compute (policy + classifier + frames): {a['fold_vs_max']['compute_s']:.2f}x less than max (goal >= 5x): "
        f"{'met' if a['fold_vs_max']['compute_s'] >= 5 else 'NOT met'}; {vf['compute_s']:.2f}x less than the "
        "frontier",
    ]
    rnd = modes.get("random:" + name.partition(":")[2])
    if rnd is not None:
        from policy.runtime.results import paired_vs

        p = paired_vs(result["modes"][name]["episodes"], result["modes"][rnd["name"]]["episodes"])
        ahead = p["only_this"] > p["only_reference"]
        lines.append(f"- against random labels (same histogram, NFE {rnd['nfe_per_episode']:.0f} per episode): "
                     f"won {p['only_this']}, lost {p['only_reference']}, McNemar p {p['mcnemar_p']:.2g} "
                     f"(goal: ahead with p < 0.05): {'met' if ahead and p['mcnemar_p'] < 0.05 else 'NOT met'}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="pusht", choices=sorted(DEFAULTS))
    ap.add_argument("--ckpt")
    ap.add_argument("--classifier")
    ap.add_argument("--mapping", help="label=triple,... or JSON (default: the calibrated mapping of the task)")
    ap.add_argument("--max-triple", default=MAX_TRIPLE)
    ap.add_argument("--episodes", type=int, default=150)
    ap.add_argument("--seed", type=int, default=500000)
    ap.add_argument("--sample-seeds", default="0,1")
    ap.add_argument("--vector", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--modes", default="max,frontier,adaptive,random")
    ap.add_argument("--max-steps", type=int, help="cut episodes short (a smoke run; not for results)")
    ap.add_argument("--name")
    args = ap.parse_args()
    ckpt, art, frame = DEFAULTS[args.env]
    ckpt, art = Path(args.ckpt or ckpt), Path(args.classifier or art)
    spec = load_spec(art)
    given = args.mapping or CALIBRATED.get(args.env)
    mapping = parse_mapping_arg(given) if given else spec.mapping
    run_spec = ClassifierSpec("cnn", spec.classifier, mapping, source=spec.source, kind=spec.kind, env=spec.env)
    seeds = [int(s) for s in args.sample_seeds.split(",") if s.strip()]
    name = args.name or f"frontier_{args.env}"
    t0 = time.time()
    log(f"{args.env}: {args.modes} on seeds {args.seed}..{args.seed + args.episodes - 1} x {seeds}")
    result = run_rollouts(RolloutConfig(
        env=args.env, modes=args.modes, episodes=args.episodes, seed=args.seed, inference_seeds=seeds,
        vector=args.vector, max_triple=args.max_triple, frame_size=frame, threads=args.threads, record_phase=False,
        max_steps=args.max_steps), str(ckpt), [run_spec], progress=progress_printer(f"{args.env} frontier"))
    wall = time.time() - t0
    cmd = ("`.venv/bin/python bench/frontier.py " + " ".join(a for a in sys.argv[1:]) + "`").replace(" `", "`")
    md = [f"# {args.env}: adaptive against max and the fixed-budget frontier", "", cmd, "",
          f"Checkpoint `{ckpt}`, classifier `{art}` with mapping `{json.dumps(mapping)}`, max `{args.max_triple}`; "
          f"env seeds {args.seed}..{args.seed + args.episodes - 1} x inference seeds {seeds} "
          f"({args.episodes * len(seeds)} episodes per mode, the same in every mode); {args.threads} thread(s), "
          f"{args.vector} envs per batched call; wall time {wall / 60:.1f} min; code {result['code_version']}.", "",
          "## Against the frontier", "", frontier_table(result), "## Goals", "", *goals(result, "adaptive:cnn"), "",
          "## Success", "", success_table(result), "## Computation time", "", time_table(result)]
    text = "\n".join(md)
    write_text(OUT / f"{name}.json", json.dumps(result) + "\n")
    write_text(OUT / f"{name}.md", text)
    print(text)


if __name__ == "__main__":
    main()
