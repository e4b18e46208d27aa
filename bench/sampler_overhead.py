"""Sampler overhead: policy.sip.sample vs the bare network calls and vs torchdiffeq, at equal NFE.

    .venv/bin/python bench/sampler_overhead.py [--batch 1,8] [--rounds 10] [--threads 1] [--clock cpu|wall]

The network is the policy's conditional 1-D U-Net (policy/modeling_sip.py, Push-T state defaults: horizon 16,
2 action dims) with random weights; the condition is a fixed random feature vector. For each triple:
- bare:   the same `net(x, t, cond)` calls on the same inputs (the (x, t) the sampler passed, recorded once),
          in a plain loop (the floor);
- sample: `policy.sip.sample(net, x, triple, "linear", "velocity", ...)` (NFE checked);
- torchdiffeq: `odeint(f, x, linspace(1, 0, N + 1), method="euler" | "rk4")` with the same network, for
  Euler and RK4 ODE triples (torchdiffeq's fixed-grid rk4 is the 3/8 rule: 4 calls a step, NFE checked).
- sampler alone: `sample` with a model that returns its input (no network): the sampler's own cost.
Runs are interleaved in rounds so that outside load hits all alike; the table shows the minimum over
rounds (load only adds time) and the overhead is min(sample) / min(bare) - 1; the JSON also has the median
of the per-round ratios and the wall-clock minima. The clock is this thread's CPU time by default
(`--clock wall` for wall time): with one torch thread all work runs on the calling thread, and on a shared
machine wall time mostly measures the other processes. CPU, `--threads` torch threads (default 1).
Writes bench/out/sampler_overhead.json and .md and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from policy.sip import sample  # noqa: E402
from policy.triple import Triple  # noqa: E402

TRIPLES = (
    "1:euler:ode",
    "10:euler:ode",
    "100:euler:ode",
    "10:heun:ode",
    "10:rk4:ode",
    "10:euler:sde",
    "10:heun:sde:tweedie",
    "100:heun:sde:tweedie",
)


def build_network() -> tuple[Callable[..., torch.Tensor], int, int, int, str]:
    """(net(x, t, cond), horizon, action_dim, cond_dim, description)."""
    from policy.configuration_sip import SIPConfig
    from policy.modeling_sip import SIPPolicy, count_parameters

    cfg = SIPConfig()
    policy = SIPPolicy(cfg).eval()
    cond_dim = policy.state_encoder.out_dim if policy.state_encoder is not None else 0
    desc = (
        f"policy/modeling_sip.py ConditionalUnet1d, down_dims {list(cfg.down_dims)}, "
        f"{count_parameters(cfg) / 1e6:.2f}M parameters (whole policy), {cfg.activation}"
    )
    return policy.net, cfg.horizon, cfg.action_dim, cond_dim, desc


def make_runs(
    net: Callable[..., torch.Tensor],
    odeint: Callable[..., torch.Tensor],
    x: torch.Tensor,
    cond: torch.Tensor,
    triple: Triple,
) -> tuple[dict[str, Callable[[], None]], dict[str, int]]:
    """The timed callables for one (inputs, triple): bare calls, policy.sip.sample, torchdiffeq."""
    counter = {"n": 0}
    # The bare loop replays exactly the (x, t) the sampler hands the network (recorded once).
    recorded: list[tuple[torch.Tensor, torch.Tensor]] = []

    def counted(y: torch.Tensor, t: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        counter["n"] += 1
        return net(y, t, c)

    def recording(y: torch.Tensor, t: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        recorded.append((y.clone(), t.clone()))
        return net(y, t, c)

    sample(recording, x, triple, "linear", "velocity", generator=torch.Generator().manual_seed(1), cond=cond)
    assert len(recorded) == triple.nfe

    def bare() -> None:
        for y, t in recorded:
            counted(y, t, cond)

    def free(y: torch.Tensor, t: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        counter["n"] += 1
        return y

    def ours_free() -> None:  # the sampler's own cost: a network that costs nothing
        gen = torch.Generator().manual_seed(1)
        sample(free, x, triple, "linear", "velocity", generator=gen, cond=cond)

    def ours() -> None:
        gen = torch.Generator().manual_seed(1)
        result = sample(counted, x, triple, "linear", "velocity", generator=gen, cond=cond)
        assert result.nfe == triple.nfe

    runs: dict[str, Callable[[], None]] = {"bare": bare, "sample": ours, "free": ours_free}
    if triple.mode == "ode" and triple.last == "none" and triple.solver in ("euler", "rk4"):
        grid = torch.linspace(1.0, 0.0, triple.steps + 1)

        def theirs() -> None:
            odeint(lambda t, y: counted(y, t, cond), x, grid, method=triple.solver)

        runs["torchdiffeq"] = theirs
    return runs, counter


def timed(fn: Callable[[], object]) -> tuple[float, float]:
    """(wall seconds, this thread's CPU seconds). With one torch thread every op runs on this thread, so the
    CPU time leaves out the time other processes held the core (the machine is shared)."""
    wall, cpu = time.perf_counter(), time.thread_time()
    fn()
    return time.perf_counter() - wall, time.thread_time() - cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", default="1,8", help="comma-separated batch sizes")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--clock", choices=("cpu", "wall"), default="cpu", help="thread CPU time (default) or wall"
    )
    ap.add_argument("--out", default=str(ROOT / "bench" / "out"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from torchdiffeq import odeint

    net, horizon, action_dim, cond_dim, desc = build_network()
    rows = []
    with torch.no_grad():
        for batch in [int(b) for b in args.batch.split(",")]:
            g = torch.Generator().manual_seed(0)
            x = torch.randn(batch, horizon, action_dim, generator=g)
            cond = torch.randn(batch, cond_dim, generator=g)
            for text in TRIPLES:
                triple = Triple.parse(text)
                nfe = triple.nfe
                runs, counter = make_runs(net, odeint, x, cond, triple)
                for fn in runs.values():  # warm-up, and check torchdiffeq's NFE
                    counter["n"] = 0
                    fn()
                    if fn is not runs["bare"]:
                        assert counter["n"] == nfe, (text, counter["n"], nfe)
                times: dict[str, list[float]] = {k: [] for k in runs}
                walls: dict[str, list[float]] = {k: [] for k in runs}
                for r in range(args.rounds):
                    order = list(runs.items())
                    for key, fn in (
                        order[::-1] if r % 2 else order
                    ):  # alternate the order: no run always first
                        wall, cpu = timed(fn)
                        walls[key].append(wall)
                        times[key].append(cpu if args.clock == "cpu" else wall)
                # Minimum over rounds: outside load only ever adds time, so the minimum is the best estimate
                # of the uncontended cost; the median of per-round ratios is kept as a cross-check.
                med = {k: min(v) for k, v in times.items()}
                ratio = med["sample"] / med["bare"]
                ratio_med = statistics.median(
                    s / b for s, b in zip(times["sample"], times["bare"], strict=True)
                )
                row = {
                    "batch": batch,
                    "triple": str(triple),
                    "nfe": nfe,
                    "bare_ms": 1e3 * med["bare"],
                    "sample_ms": 1e3 * med["sample"],
                    "overhead_pct": 100.0 * (ratio - 1.0),
                    "overhead_pct_median_of_rounds": 100.0 * (ratio_med - 1.0),
                    "per_call_ms": 1e3 * med["bare"] / nfe,
                    "sampler_only_ms": 1e3 * med["free"],
                    "sampler_only_pct": 100.0 * med["free"] / med["bare"],
                    "wall_min_ms": {k: 1e3 * min(v) for k, v in walls.items()},
                }
                if "torchdiffeq" in med:
                    row["torchdiffeq_ms"] = 1e3 * med["torchdiffeq"]
                    row["torchdiffeq_vs_sample"] = med["torchdiffeq"] / med["sample"]
                rows.append(row)
                print(f"  {batch=} {text}: overhead {row['overhead_pct']:+.1f}%", file=sys.stderr)

    meta = {
        "network": desc,
        "threads": args.threads,
        "clock": args.clock,
        "rounds": args.rounds,
        "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(),
        "load_average": os.getloadavg(),
        "command": "bench/sampler_overhead.py " + " ".join(sys.argv[1:]),
    }
    lines = [
        f"Sampler overhead at equal NFE, {args.threads} thread(s), {args.clock} time, minimum of {args.rounds} "
        "interleaved rounds. "
        f"Network: {desc}. Load average at the end: {', '.join(f'{v:.1f}' for v in meta['load_average'])}.",
        "",
        "| batch | triple | NFE | per call (ms) | bare (ms) | sample (ms) | overhead | sampler alone (ms, %) "
        "| torchdiffeq (ms) | torchdiffeq / sample |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        td = f"{r['torchdiffeq_ms']:.2f}" if "torchdiffeq_ms" in r else "-"
        tr = f"{r['torchdiffeq_vs_sample']:.3f}" if "torchdiffeq_vs_sample" in r else "-"
        lines.append(
            f"| {r['batch']} | {r['triple']} | {r['nfe']} | {r['per_call_ms']:.3f} | {r['bare_ms']:.2f} | "
            f"{r['sample_ms']:.2f} | {r['overhead_pct']:+.1f}% | {r['sampler_only_ms']:.3f} "
            f"({r['sampler_only_pct']:.1f}%) | {td} | {tr} |"
        )
    table = "\n".join(lines)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, text in (
        ("sampler_overhead.json", json.dumps({"meta": meta, "rows": rows}, indent=2)),
        ("sampler_overhead.md", table + "\n"),
    ):
        tmp = out / (name + ".tmp")
        tmp.write_text(text)
        tmp.replace(out / name)
    print(table)


if __name__ == "__main__":
    main()
