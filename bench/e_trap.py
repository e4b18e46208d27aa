"""Does the classifier's End label cost the last pixels? Push-T's E during a running episode, measured.

On Push-T the oracle's E is the coverage that ends the episode (> 0.95), so a running episode is never at E;
but the CNN says E on ~7% of the calls, on frames where the T is almost in place, and a calibrated mapping
can give E a cheap triple, with which an episode may stall just short of the goal coverage. This benchmark
counts runs of E labels in a rollout result (its max and adaptive modes) and the episodes lost inside them,
reruns adaptive on the same episodes with another triple for E (`--e-triple`; default: C's), or with the
result's own mapping and escalation (`--escalate E:3`: an E kept more than 3 control steps in a row gets
`--escalate-triple`, default max), and compares them with max, paired episode by episode. Measured figures:
docs/results.md.

    .venv/bin/python bench/e_trap.py --result bench/out/dasip_pusht_rollouts.json [--e-triple T | --escalate E:3]
    [--rerun R.json ...]   # reruns made beforehand (`dasip rollout --modes adaptive ...`), e.g. beside the result

Also writes NAME.combined.json: the result with the reruns' modes added, in the rollout format, so that
bench/pool_results.py pools these across seed ranges.

RESULT is a rollout result with `max` and `adaptive:NAME` (bench/dasip.py's dasip_ENV_rollouts.json, or
`dasip rollout --json`). The rerun uses the result's checkpoint, classifier, seeds and options; max is the
result's own (same machine: the runs repeat episode for episode; wall times compare only where the machine
was equally loaded). Writes bench/out/NAME.json and .md (`--name`, default e_trap).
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
sys.path.insert(0, str(ROOT / "bench"))

import torch  # noqa: E402
from dasip import OUT, write_text  # noqa: E402
from pool_results import fail, load  # noqa: E402

from policy.runtime import RolloutConfig, run_rollouts, success_table, summarise, time_table  # noqa: E402
from policy.triple import Triple  # noqa: E402


def e_runs(result: dict[str, Any], mode: str, run: int) -> dict[str, Any]:
    """Episodes of `mode` with `run` or more E labels in a row, and how they and max ended."""
    mx = {(e["sample_seed"], e["seed"]): e["success"] for e in result["modes"]["max"]["episodes"]}
    eps = result["modes"][mode]["episodes"]
    hit = [e for e in eps if "E" * run in "".join(lab or "-" for lab in e["log"]["label"])]
    calls = sum(len(e["log"]["label"]) for e in eps)
    e_calls = sum(lab == "E" for e in eps for lab in e["log"]["label"])
    escalated = sum(bool(x) for e in eps for x in e["log"].get("escalated") or ())
    lost = [e for e in eps if not e["success"] and mx[(e["sample_seed"], e["seed"])]]
    return {"episodes": len(eps), "e_share": e_calls / calls if calls else None,
            "escalated_share": escalated / calls if calls else None, "with_run": len(hit),
            "with_run_success": sum(e["success"] for e in hit),
            "with_run_max_success": sum(mx[(e["sample_seed"], e["seed"])] for e in hit),
            "lost_vs_max": len(lost), "lost_vs_max_in_run": sum(e in hit for e in lost),
            "lost_max_coverage": sorted(round(e["max_coverage"], 3) for e in lost if e["max_coverage"] is not None)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--result", type=Path, default=OUT / "dasip_pusht_rollouts.json")
    ap.add_argument("--run", type=int, default=5, help="E labels in a row that count as a run")
    ap.add_argument("--e-triple", help="the triple E gets in the rerun (default: C's)")
    ap.add_argument("--escalate", help="rerun with the result's mapping and this escalation instead (e.g. E:3)")
    ap.add_argument("--escalate-triple", help="the escalated steps' triple (default: the result's max triple)")
    ap.add_argument("--rerun", type=Path, nargs="+", help="use these results' adaptive modes as reruns (each a "
                    "`dasip rollout --modes adaptive` with a change, on the same seeds and options) instead of "
                    "running one")
    ap.add_argument("--name", default="e_trap", help="output name under bench/out")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.time()
    base = load(args.result)
    adaptive = [m for m in base["order"] if m.startswith("adaptive:")]
    if "max" not in base["modes"] or not adaptive:
        fail(f"{args.result}: needs the max mode and an adaptive mode")
    mode = adaptive[0]
    clf = base["classifiers"][0]
    mapping = dict(base["mapping"])
    if "E" not in mapping or "C" not in mapping:
        fail(f"{args.result}: its mapping has no E or no C label ({mapping})")
    if args.escalate and args.e_triple:
        fail("--e-triple and --escalate: give one of the two")
    if args.escalate_triple and not args.escalate:
        fail("--escalate-triple needs --escalate")
    try:
        e_triple = str(Triple.parse(args.e_triple)) if args.e_triple else mapping["C"]
        esc_triple = str(Triple.parse(args.escalate_triple)) if args.escalate_triple else base["max_triple"]
    except ValueError as exc:
        fail(f"--e-triple / --escalate-triple: {exc}")
    escalate = None
    if args.escalate:
        from policy.runtime import RuntimeConfigError
        from policy.runtime.controller import parse_escalate

        try:
            escalate = parse_escalate(args.escalate)
        except RuntimeConfigError as exc:
            fail(f"--{exc}")
    fixed = dict(mapping) if escalate else {**mapping, "E": e_triple}
    cfg = base["config"]

    change = f"escalation {args.escalate} -> {esc_triple}" if escalate else f"E -> {fixed['E']}"
    if args.rerun:
        reruns = [load(path) for path in args.rerun]
        changes = []
        seen = set(base["modes"])
        for path, r in zip(args.rerun, reruns, strict=True):
            name = r["order"][0]
            if r["seeds"] != base["seeds"] or name in seen or not name.startswith("adaptive:"):
                fail(f"--rerun {path}: needs the result's seeds and an adaptive mode of another name")
            seen.add(name)
            changes.append(f"{name} from {path} (mapping {json.dumps(r['mapping'])}, escalation "
                           f"{r['options'].get('escalate')} -> {r['options'].get('escalate_triple')})")
        change = "; ".join(changes)
    else:
        # the app's artifact loader, as dasip rollout uses
        from app.cli.commands_rollout import classifier_specs

        what = (f"escalate-{'-'.join(f'{k}{v}' for k, v in escalate.items())}" if escalate
                else f"E-{e_triple.replace(':', '-')}")
        spec = classifier_specs([f"cnn-{what}={clf['source']}"])[0]
        print(f"rerunning {mode} with {change} on {len(base['seeds']['env'])} env seeds x inference seeds "
              f"{base['seeds']['sample_seeds']}", flush=True)
        reruns = [run_rollouts(RolloutConfig(
            env=base["env"], modes="adaptive", episodes=cfg["episodes"],
            seed=cfg["seed"], inference_seeds=base["seeds"]["sample_seeds"], vector=cfg["vector"], mapping=fixed,
            max_triple=base["max_triple"], frame_size=cfg["frame_size"], action_steps=cfg.get("action_steps"),
            max_steps=cfg.get("max_steps"),
            confidence_threshold=cfg.get("confidence_threshold"), smoothing=cfg.get("smoothing", "none"),
            hold=cfg.get("hold", 2), hold_up=cfg.get("hold_up"), escalate=escalate,
            escalate_triple=esc_triple if escalate else None), cfg["ckpt"], [spec])]
    new_modes = [r["order"][0] for r in reruns]
    # the result with the reruns' modes added, in the rollout format (bench/pool_results.py pools these)
    combined = {k: base[k] for k in ("format", "format_version", "env", "checkpoint", "mapping", "max_triple",
                                     "options", "seeds", "classifiers")}
    combined["code_version"] = base.get("code_version", "")
    combined["modes"] = {"max": base["modes"]["max"], mode: base["modes"][mode],
                         **{m: r["modes"][m] for m, r in zip(new_modes, reruns, strict=True)}}
    combined["order"] = ["max", mode, *new_modes]
    combined["summary"] = summarise(combined)
    write_text(OUT / f"{args.name}.combined.json", json.dumps(combined) + "\n")
    stats = {m: e_runs(combined, m, args.run) for m in [mode, *new_modes]}
    out = {"command": sys.argv, "result": str(args.result), "mapping": mapping,
           "fixed_mapping": None if args.rerun else fixed,
           "escalate": escalate, "escalate_triple": esc_triple if escalate else None, "run": args.run,
           "e_runs": stats, "summary": combined["summary"], "reruns": [str(p) for p in args.rerun or []]}
    write_text(OUT / f"{args.name}.json", json.dumps(out) + "\n")
    seeds = base["seeds"]["env"]
    md = ["# The End-label trap on Push-T", "", f"`.venv/bin/python {' '.join(sys.argv)}`", "",
          f"Result `{args.result}` (env seeds {seeds[0]}..{seeds[-1]} x inference seeds "
          f"{base['seeds']['sample_seeds']}); mapping `{json.dumps(mapping)}`; the rerun: {change}.", "",
          f"| Mode | E share of calls | Escalated calls | Episodes with {args.run}+ E in a row | ... of them solved "
          "| ... solved by max | Lost vs max | ... of those in an E run | Max coverage of the lost |",
          "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for name, s in stats.items():
        md.append(f"| {name} | {100 * (s['e_share'] or 0):.1f}% | {100 * (s['escalated_share'] or 0):.1f}% "
                  f"| {s['with_run']} | {s['with_run_success']} "
                  f"| {s['with_run_max_success']} | {s['lost_vs_max']} | {s['lost_vs_max_in_run']} "
                  f"| {', '.join(map(str, s['lost_max_coverage'])) or '-'} |")
    md += ["", "Success, paired with max on the same episodes:", "", success_table(combined),
           "Computation time (max and the first adaptive row from the result, the others from the reruns; wall "
           "times compare only where the machine was equally loaded):", "",
           time_table(combined), f"Rerun wall time {time.time() - t0:.0f} s.", ""]
    text = "\n".join(md)
    write_text(OUT / f"{args.name}.md", text)
    print(text)


if __name__ == "__main__":
    main()
