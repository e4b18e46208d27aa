"""What would a perfect phase classifier buy? The DASIP ceiling with the simulator's own phase labels.

When random labels with the CNN's label histogram do as well as the CNN (bench/dasip.py on Push-T), is the
classifier at fault or the phases? This asks whether the phases themselves predict the budget a step needs:
the mapping is calibrated on the ORACLE phase labels (policy.runtime.calibrate with no classifier; validation
seeds 300000..), then one rollout run on the test seeds 100000.. compares, on the same seeds and checkpoint:
max, oracle labels under that mapping, random labels drawn from the oracle run's label histogram (the same
triples, at random steps), and the matched-NFE fixed triple. If the oracle beats random at the same NFE,
phase-aware allocation has value on this task and a better classifier can reach it; if not, the phases do not
say which steps need the budget.

    .venv/bin/python bench/oracle_ceiling.py --ckpt checkpoints/pusht_lowdim_v2 --val-episodes 150 --margin-se 1

Writes bench/out/oracle_ceiling.json (calibration evidence + rollout result) and oracle_ceiling.md; the
calibration journals to bench/out/oracle_ceiling.journal.jsonl, so a stopped run resumes (--fresh restarts).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import torch  # noqa: E402
from dasip import FRAME_SIZE, GRIDS, OUT, calibration_table, log, progress_printer, write_text  # noqa: E402

from policy.runtime import (  # noqa: E402
    CalibrationConfig,
    RolloutConfig,
    calibrate,
    run_rollouts,
    success_table,
    time_table,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", default="checkpoints/pusht_lowdim_v2")
    ap.add_argument("--env", default="pusht")
    ap.add_argument("--val-seed", type=int, default=300000)
    ap.add_argument("--val-episodes", type=int, default=150)
    ap.add_argument("--tolerance", type=float, default=0.02)
    ap.add_argument("--margin-se", type=float, default=1.0)
    ap.add_argument("--min-share", type=float, default=0.1)
    ap.add_argument("--backoff-slack", type=int, default=1)
    ap.add_argument("--grid", choices=tuple(GRIDS), default="ode-euler-last")
    ap.add_argument("--seed", type=int, default=100000)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--sample-seeds", default="0,1,2")
    ap.add_argument("--vector", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--fresh", action="store_true", help="delete the calibration journal first")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.time()
    OUT.mkdir(parents=True, exist_ok=True)
    journal = OUT / "oracle_ceiling.journal.jsonl"
    if args.fresh:
        journal.unlink(missing_ok=True)
    seeds = [int(s) for s in args.sample_seeds.split(",")]
    # the same base mapping as the committed CNN artifact's (the paper's, on the labels the task produces)
    base = json.loads((ROOT / "checkpoints" / f"{args.env}_cnn" / "manifest.json").read_text())["mapping"]
    log(f"{args.env}: calibrating on the oracle's phase labels, seeds {args.val_seed}.."
        f"{args.val_seed + args.val_episodes - 1}")
    calib = calibrate(CalibrationConfig(
        env=args.env, mapping=base, grid=GRIDS[args.grid], seed=args.val_seed,
        episodes=args.val_episodes, inference_seeds=[seeds[0]], tolerance=args.tolerance, min_share=args.min_share,
        margin_se=args.margin_se, backoff_slack=args.backoff_slack, test_seed=args.seed,
        test_episodes=args.episodes, vector=args.vector, frame_size=FRAME_SIZE[args.env]), args.ckpt, None,
        journal=journal, progress=progress_printer("oracle calibration", every=0.0))
    log(f"mapping {json.dumps(calib['mapping'])}; rollouts on the test seeds")
    result = run_rollouts(RolloutConfig(
        env=args.env, modes="max,oracle,random,matched", episodes=args.episodes,
        seed=args.seed, inference_seeds=seeds, vector=args.vector, mapping=calib["mapping"],
        max_triple=calib["max_triple"], frame_size=FRAME_SIZE[args.env]), args.ckpt,
        progress=progress_printer("rollouts"))
    write_text(OUT / "oracle_ceiling.json", json.dumps({"command": sys.argv, "calibration": calib,
                                                         "rollouts": result}, indent=1) + "\n")
    md = ["# The DASIP ceiling: the mapping calibrated on oracle phase labels", "",
          f"`.venv/bin/python {' '.join(sys.argv)}`", "",
          f"Checkpoint `{args.ckpt}`, {args.env}; test seeds {args.seed}..{args.seed + args.episodes - 1} x "
          f"inference seeds {args.sample_seeds}, {args.vector} envs side by side, {args.threads} torch thread(s), "
          f"CPU. Mapping: `{json.dumps(calib['mapping'])}`.", "",
          calibration_table(calib), "", "Computation time:", "", time_table(result), "Success:", "",
          success_table(result), f"Total wall time {time.time() - t0:.0f} s.", ""]
    text = "\n".join(md)
    write_text(OUT / "oracle_ceiling.md", text)
    print(text)


if __name__ == "__main__":
    main()
