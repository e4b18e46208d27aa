"""Pieces the closed-loop benchmarks share (bench/sip_ablation.py, bench/action_steps.py)."""

from __future__ import annotations

import argparse


def add_eval_args(ap: argparse.ArgumentParser, vector: int) -> None:
    """Checkpoint, task, and the test episodes every cell is evaluated on (Push-T's test seeds 100000..)."""
    ap.add_argument("--ckpt", default="checkpoints/pusht_lowdim")
    ap.add_argument("--env", default="pusht")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=100000)
    ap.add_argument("--vector", type=int, default=vector, help="envs per batched policy call")
    ap.add_argument("--threads", type=int, default=1)
