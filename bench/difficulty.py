"""A CNN trained on the policy's own difficulty signal against a CNN trained on phase labels, at equal budget.

    .venv/bin/python bench/difficulty.py [--ckpt checkpoints/pusht_lowdim_v2] [--episodes 12] [--record-seed 400000]
        [--record-triple 5:euler:ode:euler] [--every 4] [--horizon 16] [--signal-seeds 0,1]
        [--cheap 1:euler:ode:euler] [--costly 25:euler:ode:euler] [--epochs 30] [--test-episodes 100]
        [--test-seed 500000] [--sample-seeds 0] [--vector 50] [--threads 1] [--modes M,...]
        [--max-steps N] [--work DIR] [--name difficulty_pusht] [--fresh]

1. Records `--episodes` closed-loop episodes of the policy at `--record-triple` on env seeds 400000.. (no other
   benchmark uses them) with every step's frame (96 px, the runtime's classifier frame) and simulator state.
2. Measures the difficulty signal on every `--every`-th step (policy.runtime.difficulty): both triples from
   the restored state for `--horizon` steps with shared noise, per `--signal-seeds` seed.
3. Labels: the oracle phases of those frames (what a careful annotator gives: policy/envs/oracle.py) and the
   signal's L/H. For a comparison at equal budget the signal labels the same share of frames H as the phase
   labels send to the costly triple (C): the top share by gain (`relabel(share=...)`); the threshold labels
   (the product's default rule) are reported beside them.
4. Trains two CNNs (classifiers.training, the same frames, episode split, recipe and seed): phase
   (I/N/C/E, mapping C -> costly, the rest -> cheap) and signal (L/H, H -> costly).
5. Rolls out on env seeds `--test-seed`.. x `--sample-seeds`: adaptive with each CNN, random labels with each
   CNN's histogram (the same NFE), and the fixed cheap triple (`--modes` adds e.g. fixed:COSTLY); every mode
   on the same episodes, so every comparison is paired (Newcombe's interval, McNemar's exact test).

Steps 1-5 are cached in bench/out/difficulty/ (`--fresh` redoes them). Writes bench/out/<name>.json and
bench/out/<name>.md. Sized for about 20 minutes on one thread of the shared 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from bench.dasip import OUT, log, progress_printer, write_text  # noqa: E402
from policy.runtime import ClassifierSpec, RolloutConfig, run_rollouts  # noqa: E402
from policy.runtime.difficulty import labelled_frames, measure_difficulty, read_labels, relabel, write_labels  # noqa: E402
from policy.runtime.results import paired_vs  # noqa: E402

WORK = OUT / "difficulty"
FRAME = 96


def record(args: argparse.Namespace, policy: Any) -> Path:
    from policy.runtime.recording import record_rollouts

    path = WORK / f"rollouts-{args.episodes}ep-{args.record_seed}-{args.record_triple.replace(':', '_')}"
    if not (path / ".zattrs").exists():
        log(f"recording {args.episodes} episodes at {args.record_triple} on seeds {args.record_seed}..")
        t0 = time.time()
        info = record_rollouts(policy, "pusht", path, episodes=args.episodes, seed=args.record_seed,
                               triple=args.record_triple, vector=args.episodes, frame_size=FRAME,
                               max_steps=args.max_steps)
        log(f"  {info['successes']}/{info['episodes']} successful, {info['steps']} steps, {time.time() - t0:.0f} s")
    return path


def signal(args: argparse.Namespace, policy: Any, store: Path) -> dict[str, Any]:
    path = WORK / (f"labels-{store.name}-every{args.every}-h{args.horizon}-s{args.signal_seeds.replace(',', '_')}-"
                   f"{args.cheap.replace(':', '_')}-vs-{args.costly.replace(':', '_')}.json")
    if path.exists():
        return read_labels(path)
    log(f"difficulty signal: {args.cheap} vs {args.costly}, every {args.every}, horizon {args.horizon}")
    doc = measure_difficulty({"cheap": args.cheap, "costly": args.costly, "every": args.every,
                              "horizon": args.horizon, "inference_seeds": [int(s) for s in args.signal_seeds.split(",")],
                              "batch": 512, "threads": args.threads}, policy, store,
                             progress=progress_printer("signal", 0.1))
    log(f"  {doc['measure']['wall_s']:.0f} s for {doc['measure']['states']} states")
    write_labels(doc, path)
    return doc


def train(args: argparse.Namespace, doc: dict[str, Any], store: Path, target: str, mapping: dict[str, str]) -> Path:
    from classifiers.data import LabelledFrames
    from classifiers.training import train_classifier

    out = WORK / "artifacts" / f"{target}-{Path(doc['store']['name']).name}-{len(doc['rows'])}f-{doc['rule']['share']}"
    if (out / "manifest.json").exists():
        return out
    fields = labelled_frames(doc, store, target=target, frame_size=FRAME)
    classes = fields["classes"]
    log(f"training the {target} CNN on {len(classes)} classes {classes}, {len(fields['targets'])} frames")
    train_classifier(LabelledFrames(**fields, mapping={c: mapping[c] for c in classes}), out, kind="cnn", seed=0,
                     epochs=args.epochs, patience=8, latency_runs=20, device="cpu", class_weighting=False,
                     snapshot={"id": f"difficulty-{target}", "hash": doc.get("created_at", ""), "env": "pusht"},
                     overwrite=True)
    return out


def spec(name: str, path: Path) -> ClassifierSpec:
    from classifiers.artifact import load_artifact, read_manifest

    m = read_manifest(path)
    return ClassifierSpec(name, load_artifact(path), dict(m.mapping), source=str(path), kind=m.kind, env=m.env,
                          info={"test_accuracy": m.metrics.get("test", {}).get("accuracy"),
                                "balanced_accuracy": m.metrics.get("test", {}).get("balanced_accuracy")})


def mode_rows(result: dict[str, Any]) -> list[str]:
    modes, summ = result["modes"], result["summary"]["modes"]
    out = ["| mode | success | NFE / episode | NFE / call | labels | vs fixed cheap (paired) |",
           "|---|---:|---:|---:|---|---|"]
    cheap = next(n for n in result["order"] if n.startswith("fixed:") and n.endswith(ARGS.cheap))
    for name in result["order"]:
        s = summ[name]
        p = paired_vs(modes[name]["episodes"], modes[cheap]["episodes"]) if name != cheap else None
        counts = {str(k): v for k, v in (s.get("label_histogram") or {}).items() if k not in (None, "None")}
        total = sum(counts.values()) or 1
        hist = ", ".join(f"{k} {100 * v / total:.0f}%" for k, v in sorted(counts.items())) or "-"
        vs = (f"{p['diff_points']:+.1f} ({p['ci95_points'][0]:+.1f} to {p['ci95_points'][1]:+.1f}), "
              f"won {p['only_this']} / lost {p['only_reference']}") if p else "-"
        out.append(f"| {s['title']} | {100 * s['success_rate']:.1f}% ({s['n_success']}/{s['episodes']}) | "
                   f"{s['nfe_per_episode']:.0f} | {s['nfe_per_call']:.1f} | {hist} | {vs} |")
    return out


def pair_line(result: dict[str, Any], a: str, b: str) -> str:
    p = paired_vs(result["modes"][a]["episodes"], result["modes"][b]["episodes"])
    sa, sb = result["summary"]["modes"][a], result["summary"]["modes"][b]
    return (f"- {sa['title']} vs {sb['title']}: {p['diff_points']:+.1f} points (paired 95% CI "
            f"{p['ci95_points'][0]:+.1f} to {p['ci95_points'][1]:+.1f}), won {p['only_this']}, lost "
            f"{p['only_reference']}, McNemar p {p['mcnemar_p']:.2g}; NFE per episode {sa['nfe_per_episode']:.0f} vs "
            f"{sb['nfe_per_episode']:.0f}")


def evidence_rows(doc: dict[str, Any]) -> list[str]:
    out = ["| oracle phase | frames | H (threshold) | mean gain | gain > 0 | costly worse | divergence (px) | "
           "success within H: cheap / costly |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for letter, s in [*doc["summary"]["by_phase"].items(), ("all", doc["summary"]["all"])]:
        part = doc["rows"] if letter == "all" else [r for r in doc["rows"] if r["oracle_phase"] == letter]
        pos = float(np.mean([r["gain"] > 1e-9 for r in part]))
        out.append(f"| {letter} | {s['frames']} | {100 * s['share_H']:.0f}% | {s['mean_gain']:+.4f} | {100 * pos:.0f}% | "
                   f"{100 * s['share_costly_worse']:.0f}% | {s['mean_divergence_px']:.1f} | "
                   f"{100 * s['cheap_success']:.0f}% / {100 * s['costly_success']:.0f}% |")
    return out


def main() -> None:
    global ARGS
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", default="checkpoints/pusht_lowdim_v2")
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--record-seed", type=int, default=400000)
    ap.add_argument("--record-triple", default="5:euler:ode:euler")
    ap.add_argument("--every", type=int, default=4)
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--signal-seeds", default="0,1")
    ap.add_argument("--threshold", type=float, default=0.02)
    ap.add_argument("--cheap", default="1:euler:ode:euler")
    ap.add_argument("--costly", default="25:euler:ode:euler")
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--test-episodes", type=int, default=100)
    ap.add_argument("--test-seed", type=int, default=500000)
    ap.add_argument("--sample-seeds", default="0")
    ap.add_argument("--vector", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--modes", help="rollout modes (default: adaptive,random,fixed:CHEAP)")
    ap.add_argument("--max-steps", type=int, help="cut episodes short (a smoke run; not for results)")
    ap.add_argument("--work", help="cache folder (default bench/out/difficulty)")
    ap.add_argument("--name", default="difficulty_pusht")
    ap.add_argument("--fresh", action="store_true")
    ARGS = args = ap.parse_args()
    global WORK
    WORK = Path(args.work) if args.work else WORK
    import torch

    from policy.runtime.rollout import load_policy
    from policy.triple import Triple

    torch.set_num_threads(args.threads)
    args.cheap, args.costly = str(Triple.parse(args.cheap)), str(Triple.parse(args.costly))
    if args.fresh and WORK.exists():
        shutil.rmtree(WORK)
    t0 = time.time()
    policy = load_policy(args.ckpt)
    store = record(args, policy)
    doc = relabel(signal(args, policy, store), threshold=args.threshold)
    by_threshold = {"rule": doc["rule"], "summary": json.loads(json.dumps(doc["summary"]))}
    c_share = float(np.mean([r["oracle_phase"] == "C" for r in doc["rows"]]))
    matched = relabel(json.loads(json.dumps(doc)), threshold=args.threshold, share=c_share)
    t_signal = time.time() - t0
    write_text(OUT / f"{args.name}.md", "\n".join([  # the signal alone, in case the rest does not finish
        "# Difficulty signal (partial: the CNNs and rollouts had not finished)", "",
        f"{doc['measure']['states']} states of {doc['store']['episodes']} episodes, cheap `{args.cheap}` vs costly "
        f"`{args.costly}`, horizon {args.horizon}, seeds {args.signal_seeds}; {t_signal / 60:.1f} min", "",
        *evidence_rows(doc), ""]) + "\n")
    phase_map = {c: args.costly if c == "C" else args.cheap for c in "INGSCE"}
    arts = {"phase": train(args, matched, store, "phase", phase_map),
            "signal": train(args, matched, store, "budget", {"L": args.cheap, "H": args.costly})}
    specs = [spec(name, path) for name, path in arts.items()]
    t_train = time.time() - t0 - t_signal
    seeds = [int(s) for s in args.sample_seeds.split(",")]
    modes = args.modes or f"adaptive,random,fixed:{args.cheap}"
    cached = WORK / (f"rollouts-{len(matched['rows'])}f-{modes.replace(':', '_').replace(',', '+')}-"
                     f"{args.test_seed}x{args.test_episodes}-s{args.sample_seeds.replace(',', '_')}.json")
    if cached.exists():
        result = json.loads(cached.read_text())
    else:
        log(f"rollouts: {modes} on seeds {args.test_seed}..{args.test_seed + args.test_episodes - 1} x {seeds}")
        result = run_rollouts(RolloutConfig(env="pusht", modes=modes, episodes=args.test_episodes,
                                            seed=args.test_seed, inference_seeds=seeds, vector=args.vector,
                                            frame_size=FRAME, threads=args.threads, record_phase=False,
                                            max_steps=args.max_steps),
                              args.ckpt, specs, progress=progress_printer("rollouts", 0.05))
        write_text(cached, json.dumps(result) + "\n")  # before the report: a report bug costs no rerun
    wall = time.time() - t0
    report(args, doc, by_threshold, matched, c_share, specs, result, wall, t_signal, t_train)


def report(args: argparse.Namespace, doc: dict[str, Any], by_threshold: dict[str, Any], matched: dict[str, Any],
           c_share: float, specs: list[ClassifierSpec], result: dict[str, Any], wall: float, t_signal: float,
           t_train: float) -> None:
    cmd = "`.venv/bin/python bench/difficulty.py" + "".join(f" {a}" for a in sys.argv[1:]) + "`"
    rows = matched["rows"]
    cplus = float(np.mean([r["phase_budget"] == "C+" for r in rows if r["oracle_phase"] == "C"]))
    nonc_h = float(np.mean([r["label"] == "H" for r in rows if r["oracle_phase"] != "C"] or [0.0]))
    accs = {s.name: s.info for s in specs}
    md = [
        "# Difficulty signal against phase labels (Push-T)", "", cmd, "",
        f"Checkpoint `{args.ckpt}`; recorded {doc['store']['episodes']} episodes at `{args.record_triple}` on env "
        f"seeds {args.record_seed}..; signal on every {args.every}th step ({doc['measure']['states']} states), "
        f"horizon {args.horizon} steps, cheap `{args.cheap}` vs costly `{args.costly}`, inference seeds "
        f"{args.signal_seeds}; rollouts on env seeds {args.test_seed}..{args.test_seed + args.test_episodes - 1} x "
        f"inference seeds {args.sample_seeds}, {args.threads} thread(s), {result['vector']} envs per call. Wall time "
        f"{wall / 60:.1f} min (signal {t_signal / 60:.1f}, training {t_train / 60:.1f}); load average "
        f"{os.getloadavg()[0]:.1f} at the end; code {result['code_version']}.", "",
        "## The signal by oracle phase (threshold rule: gain > "
        f"{by_threshold['rule']['threshold']:g})", "", *evidence_rows(doc), "",
        f"Equal budget: the phase labels send C ({100 * c_share:.0f}% of the frames) to the costly triple, so the "
        f"signal labels the top {100 * c_share:.0f}% of frames by gain H. Of the C frames, {100 * cplus:.0f}% are "
        f"then H (C+) and {100 - 100 * cplus:.0f}% L (C-); {100 * nonc_h:.0f}% of the other frames are H.", "",
        "## The two CNNs (same frames, split, recipe and seed)", "",
        "| CNN | classes | test accuracy | balanced accuracy |", "|---|---|---:|---:|",
        *[f"| {s.name} | {', '.join(s.classifier.classes)} | {_num(accs[s.name]['test_accuracy'])} | "
          f"{_num(accs[s.name]['balanced_accuracy'])} |" for s in specs], "",
        "## Adaptive rollouts, paired", "", *mode_rows(result), "",
        pair_line(result, "adaptive:signal", "adaptive:phase"),
        pair_line(result, "adaptive:signal", "random:signal"),
        pair_line(result, "adaptive:phase", "random:phase"), "",
    ]
    text = "\n".join(md)
    payload = {"command": cmd, "args": vars(args), "wall_s": wall, "signal_s": t_signal, "train_s": t_train,
               "c_share": c_share, "c_plus_share_of_c": cplus, "signal_threshold": by_threshold,
               "signal_matched": {"rule": matched["rule"], "summary": matched["summary"]},
               "classifiers": {s.name: {"source": s.source, **s.info} for s in specs},
               "rollouts": result}
    write_text(OUT / f"{args.name}.json", json.dumps(payload) + "\n")
    write_text(OUT / f"{args.name}.md", text + "\n")
    print(text)


def _num(x: Any) -> str:
    return "-" if x is None else f"{x:.3f}"


ARGS: argparse.Namespace


if __name__ == "__main__":
    main()
