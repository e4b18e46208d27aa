"""Pool rollout results of the same configuration on disjoint seeds, and compare every mode with max, paired.

A success difference of a few points needs many episodes to settle: at 150 paired episodes the 95% interval
of adaptive-vs-max on Push-T spans about 9 points. Runs on further env seeds (same checkpoint, mapping, max
triple and options) add episodes; this joins their modes' episodes and recomputes the summary, so the paired
interval and McNemar's test use all of them.

    .venv/bin/python bench/pool_results.py RESULT.json RESULT.json ... [--name pooled]

A RESULT is what `dasip rollout --json`, a rollout job or bench/dasip.py (bench/out/dasip_ENV_rollouts.json)
writes. Modes missing from a run, or whose fixed triple differs between runs (the matched mode picks its
triple from each run's adaptive NFE), are left out with a note. The joining is policy.runtime.shards.
pool_results, which also pools the shards of a sharded rollout job. Writes bench/out/NAME.json and NAME.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from dasip import OUT, write_text  # noqa: E402

from policy.runtime import frontier_table, success_table, time_table  # noqa: E402
from policy.runtime.shards import PoolError, pool_results  # noqa: E402


def fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


def load(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        fail(f"{path}: cannot read a rollout result ({exc})")
    if data.get("format") != "dasip-rollouts" or "modes" not in data:
        fail(f"{path}: not a rollout result (format {data.get('format')!r})")
    return data


def pool(results: list[dict[str, Any]], names: list[str]) -> tuple[dict[str, Any], list[str]]:
    """policy.runtime.shards.pool_results (the one the sharded jobs use), a refusal as a one-line exit."""
    try:
        return pool_results(results, names)
    except PoolError as exc:
        fail(str(exc))
        raise  # unreachable: fail() exits


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", nargs="+", type=Path)
    ap.add_argument("--name", default="pooled")
    args = ap.parse_args()
    if len(args.results) < 2:
        fail("give two or more result files")
    names = [str(p) for p in args.results]
    pooled, notes = pool([load(p) for p in args.results], names)
    summ = pooled["summary"]["modes"]
    n = summ["max"]["episodes"]
    seeds = pooled["seeds"]["env"]
    md = [f"# Pooled rollouts: {n} episodes per mode", "",
          f"`.venv/bin/python bench/pool_results.py {' '.join(names)} --name {args.name}`", "",
          f"Env {pooled['env']}, checkpoint `{pooled['checkpoint'].get('path')}`, mapping "
          f"`{json.dumps(pooled['mapping'])}`, max `{pooled['max_triple']}`; env seeds {len(seeds)} "
          f"({seeds[0]}..{seeds[-1]}) x inference seeds {pooled['seeds']['sample_seeds']}.", ""]
    md += [f"- {line}" for line in notes] + ([""] if notes else [])
    md += ["Success (paired columns: each mode against max on the same episodes):", "", success_table(pooled),
           "Computation time (totals per inference seed over all pooled episodes):", "", time_table(pooled),
           "Against the fixed-budget frontier:", "", frontier_table(pooled)]
    text = "\n".join(md)
    write_text(OUT / f"{args.name}.json", json.dumps(pooled) + "\n")
    write_text(OUT / f"{args.name}.md", text)
    print(text)


if __name__ == "__main__":
    main()
