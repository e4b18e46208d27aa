"""The execution horizon as a fourth element: fixed settings (triple x actions per call) and adaptive with
per-label horizons, on NFE per episode, paired on the same episodes.

    .venv/bin/python bench/horizon.py [--env pusht] [--ckpt checkpoints/pusht_lowdim_v2]
        [--classifier checkpoints/pusht_cnn] [--mapping I=1:euler:ode:euler,N=...]
        [--horizon-mapping I=1:euler:ode:euler@12,...] [--calibration bench/out/horizon_calibration.json]
        [--triples 5:euler:ode:euler,10:euler:ode:euler] [--horizons 12] [--extra-modes max]
        [--episodes 50] [--seed 500000] [--sample-seeds 0] [--vector 50] [--threads 1] [--name horizon_pusht]
        [--no-default-horizon --reuse bench/out/frontier_pusht.json ...] [--from-result bench/out/NAME.result.json]

One rollout run on env seeds `--seed ..` x inference seeds, every mode on the same episodes: each fixed triple
of `--triples` at the policy's default horizon and at each of `--horizons` actions per call (fixed:T@N), the
classifier with `--mapping` (every label at the default horizon, `adaptive:cnn`) and with the per-label
horizons (`adaptive:cnn-h`: `--horizon-mapping`, or the mapping of a calibration result given with
`--calibration`, e.g. `dasip calibrate ... --horizons 12 --dry-run --json FILE`). The default seeds 500000..
play no part in choosing anything (calibrations use 300000.., the test rollouts 100000..).

Compute per episode is calls x NFE per call, so the table gives both, with the actions actually executed per
call and each mode's success paired with adaptive at the default horizon. The cheapest fixed setting (triple
and horizon) whose paired success is within 2 points of that reference is named, and each adaptive mode's NFE
per episode is set against it. With max in the run (`--extra-modes max`) the runtime's frontier table is
added. Writes bench/out/<name>.result.json (the rollout result), <name>.json (the table) and <name>.md.

Modes another run already measured on the same env seeds and inference seeds (bench/frontier.py's max, fixed
grid and adaptive:cnn) need not run again: `--no-default-horizon` runs only the horizon modes, and `--reuse`
joins the other result files' modes to the table, paired episode by episode (each (inference seed, env seed)
owns its sampler noise, so a mode's episode is the same in any run with the same vector size and code).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.dasip import OUT, load_spec, log, progress_printer, write_text  # noqa: E402
from bench.frontier import CALIBRATED, DEFAULTS, MAX_TRIPLE, parse_mapping_arg  # noqa: E402
from policy.runtime import ClassifierSpec, RolloutConfig, frontier_table, run_rollouts  # noqa: E402
from policy.runtime.results import paired_vs, summarise  # noqa: E402
from policy.triple import Triple, TripleError  # noqa: E402

REFERENCE = "adaptive:cnn"
TOLERANCE_POINTS = 2.0


def horizon_mapping(args: argparse.Namespace) -> dict[str, str] | None:
    """The per-label horizon mapping: given inline, or the `mapping` of a calibration result file."""
    if args.horizon_mapping:
        return parse_mapping_arg(args.horizon_mapping)
    if args.calibration:
        data = json.loads(Path(args.calibration).read_text())
        return parse_mapping_arg(json.dumps(data["mapping"]))
    return None


def fixed_modes(triples: list[Triple], horizons: list[int]) -> list[str]:
    return [f"fixed:{t.with_action_steps(n)}" for t in triples for n in [0, *horizons]]


def join(results: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Modes by name across result files of the same env seeds (each mode once: the first file that has it).
    Episodes are keyed by (inference seed, env seed), so modes of separate runs pair episode by episode."""
    modes: dict[str, dict[str, Any]] = {}
    seeds = None
    for r in results:
        env_seeds = r["seeds"]["env"]
        if seeds is not None and env_seeds != seeds:
            sys.exit("bench/horizon.py: the reused results ran other env seeds than this run")
        seeds = env_seeds
        for name in r["order"]:
            m = r["modes"][name]
            if name not in modes:
                modes[name] = m
            elif {e["sample_seed"] for e in m["episodes"]} - {e["sample_seed"] for e in modes[name]["episodes"]}:
                modes[name] = {**modes[name], "episodes": modes[name]["episodes"] + m["episodes"]}  # more seeds
    return modes


def rows(modes: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per mode from its episodes: success, the paired difference with the reference, calls, actions
    executed per call and NFE (computed here, so results of older code read the same)."""
    ref = modes.get(REFERENCE)
    out = []
    for name, m in modes.items():
        eps = m["episodes"]
        n, calls = len(eps), sum(e["calls"] for e in eps)
        nfe, steps, k = sum(e["nfe"] for e in eps), sum(e["steps"] for e in eps), sum(e["success"] for e in eps)
        p = None if ref is None or name == REFERENCE else paired_vs(eps, ref["episodes"])
        out.append({"mode": name, "title": m["title"], "kind": m["kind"], "success_rate": k / n, "n_success": k,
                    "episodes": n, "paired_vs_reference": p, "calls_per_episode": calls / n,
                    "actions_per_call": steps / calls, "nfe_per_call": nfe / calls, "nfe_per_episode": nfe / n,
                    "mean_steps": steps / n})
    kinds = {"max": 0, "fixed": 1, "min": 1, "adaptive": 2}
    return sorted(out, key=lambda r: (kinds.get(r["kind"], 3), r["nfe_per_episode"]))


def cheapest_fixed(table: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The fixed setting with the least NFE per episode whose paired success is within the tolerance of the
    reference (adaptive at the default horizon)."""
    ok = [r for r in table if r["kind"] in ("fixed", "max", "min") and r["paired_vs_reference"] is not None
          and r["paired_vs_reference"]["diff_points"] >= -TOLERANCE_POINTS - 1e-9]
    return min(ok, key=lambda r: r["nfe_per_episode"], default=None)


def markdown(table: list[dict[str, Any]], best: dict[str, Any] | None) -> list[str]:
    lines = [f"| Mode | Success | Diff vs {REFERENCE} (paired 95% CI) | Won / lost (McNemar p) | Calls / episode "
             "| Actions / call | NFE / call | NFE / episode |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in table:
        p = r["paired_vs_reference"]
        diff = "-" if p is None else (f"{p['diff_points']:+.1f} ({p['ci95_points'][0]:+.1f} to "
                                      f"{p['ci95_points'][1]:+.1f})")
        won = "-" if p is None else f"{p['only_this']} / {p['only_reference']} ({p['mcnemar_p']:.2g})"
        lines.append(f"| {r['title']} | {100 * r['success_rate']:.1f}% ({r['n_success']}/{r['episodes']}) | {diff} "
                     f"| {won} | {r['calls_per_episode']:.1f} | {r['actions_per_call']:.2f} "
                     f"| {r['nfe_per_call']:.1f} | {r['nfe_per_episode']:.0f} |")
    lines.append("")
    if best is None:
        lines.append(f"No fixed setting came within {TOLERANCE_POINTS:g} points of {REFERENCE} (paired).")
        return lines
    lines.append(f"Cheapest fixed setting within {TOLERANCE_POINTS:g} points of {REFERENCE} (paired): "
                 f"**{best['title']}**, {best['nfe_per_episode']:.0f} NFE per episode.")
    for r in table:
        if r["kind"] == "adaptive":
            lines.append(f"- {r['title']}: {r['nfe_per_episode']:.0f} NFE per episode, "
                         f"{best['nfe_per_episode'] / r['nfe_per_episode']:.2f}x less than that fixed setting "
                         f"(above 1: adaptive is cheaper)")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="pusht", choices=sorted(DEFAULTS))
    ap.add_argument("--ckpt")
    ap.add_argument("--classifier")
    ap.add_argument("--mapping", help="label=triple,... or JSON (default: the calibrated mapping of the task)")
    ap.add_argument("--horizon-mapping", help="label=triple@N,... or JSON: the mapping with per-label horizons")
    ap.add_argument("--calibration", help="a calibration result JSON whose mapping is the horizon mapping")
    ap.add_argument("--triples", default="5:euler:ode:euler,10:euler:ode:euler")
    ap.add_argument("--horizons", default="12", help="actions per call beside the default for the fixed triples")
    ap.add_argument("--extra-modes", default="", help="more modes, e.g. max (its 201-NFE calls are slow on CPU)")
    ap.add_argument("--max-triple", default=MAX_TRIPLE)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=500000)
    ap.add_argument("--sample-seeds", default="0")
    ap.add_argument("--vector", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-steps", type=int, help="cut episodes short (a smoke run; not for results)")
    ap.add_argument("--default-horizon", action=argparse.BooleanOptionalAction, default=True,
                    help="also run the fixed triples and adaptive:cnn at the default horizon (off: take them from "
                         "--reuse)")
    ap.add_argument("--reuse", nargs="*", default=[],
                    help="rollout result JSONs of the same env seeds whose modes join the table (paired by episode)")
    ap.add_argument("--from-result", help="a result JSON this command wrote: make the tables again, run nothing")
    ap.add_argument("--name")
    args = ap.parse_args()
    try:
        triples = [Triple.parse(t) for t in args.triples.split(",") if t.strip()]
        horizons = [int(n) for n in args.horizons.split(",") if n.strip()]
        seeds = [int(s) for s in args.sample_seeds.split(",") if s.strip()]
        hmap = horizon_mapping(args)
    except (TripleError, ValueError, OSError, KeyError) as exc:
        sys.exit(f"bench/horizon.py: {exc}")
    ckpt, art, frame = DEFAULTS[args.env]
    ckpt, art = Path(args.ckpt or ckpt), Path(args.classifier or art)
    spec = load_spec(art)
    given = args.mapping or CALIBRATED.get(args.env)
    mapping = parse_mapping_arg(given) if given else spec.mapping
    specs = [ClassifierSpec("cnn", spec.classifier, mapping, source=spec.source, kind=spec.kind, env=spec.env)]
    if not args.default_horizon:
        specs = []
    if hmap is not None:
        specs.append(ClassifierSpec("cnn-h", spec.classifier, hmap, source=spec.source, kind=spec.kind, env=spec.env))
    extra = [m for m in args.extra_modes.split(",") if m.strip()]
    fixed = [m for m in fixed_modes(triples, horizons) if args.default_horizon or "@" in m]
    modes = ",".join([*extra, *fixed, *(["adaptive"] if specs else [])])
    try:
        reused = [json.loads(Path(f).read_text()) for f in args.reuse]
    except (OSError, ValueError) as exc:
        sys.exit(f"bench/horizon.py: --reuse: {exc}")
    name = args.name or f"horizon_{args.env}"
    t0 = time.time()
    if args.from_result:  # the run is done: only the tables again (e.g. with --reuse files finished since)
        result = json.loads(Path(args.from_result).read_text())
    else:
        log(f"{args.env}: {modes} on seeds {args.seed}..{args.seed + args.episodes - 1} x {seeds}")
        result = run_rollouts(RolloutConfig(
            env=args.env, modes=modes, episodes=args.episodes, seed=args.seed, inference_seeds=seeds,
            vector=args.vector, max_triple=args.max_triple, frame_size=frame, threads=args.threads,
            record_phase=False, max_steps=args.max_steps), str(ckpt), specs,
            progress=progress_printer(f"{args.env} horizon"))
        write_text(OUT / f"{name}.result.json", json.dumps(result) + "\n")  # first: the tables are made from it
    wall = result["wall_s"] if args.from_result else time.time() - t0
    joined = join([result, *reused])
    table = rows(joined)
    best = cheapest_fixed(table)
    cmd = "`.venv/bin/python bench/horizon.py " + " ".join(sys.argv[1:]) + "`"
    load = os.getloadavg()
    md = [f"# {args.env}: the execution horizon as a fourth element", "", cmd.replace(" `", "`"), "",
          f"Checkpoint `{ckpt}` (default {result['checkpoint']['action_steps']} actions per call), classifier "
          f"`{art}`: `adaptive:cnn` with `{json.dumps(mapping)}`"
          + (f", `adaptive:cnn-h` with `{json.dumps(hmap)}`" if hmap else "") + "; "
          f"env seeds {args.seed}..{args.seed + args.episodes - 1} x inference seeds {seeds} "
          f"({args.episodes * len(seeds)} episodes per mode, the same in every mode); {args.threads} thread(s), "
          f"{args.vector} envs per batched call; wall time {wall / 60:.1f} min, load average at the end "
          f"{load[0]:.1f}; code {result['code_version']}."
          + (f" Modes joined from {', '.join(f'`{f}`' for f in args.reuse)} (the same env seeds; episodes paired "
             "by env seed and inference seed)." if args.reuse else ""), "", *markdown(table, best), ""]
    if "max" in joined:
        merged = {**result, "modes": joined, "order": list(joined)}
        merged["summary"] = summarise(merged)
        md += ["## Against max and the frontier (fixed settings: triple and horizon)", "", frontier_table(merged)]
    text = "\n".join(md)
    write_text(OUT / f"{name}.json", json.dumps({"rows": table, "cheapest_fixed": best,
                                                 "reused": args.reuse, "result": f"{name}.result.json"}) + "\n")
    write_text(OUT / f"{name}.md", text)
    print(text)


if __name__ == "__main__":
    main()
