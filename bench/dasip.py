"""DASIP compute benchmark: every rollout mode on Push-T (and Lift) with the paper's two tables.

    .venv/bin/python bench/dasip.py [--env pusht[,lift]] [--ckpt CKPT] [--classifier ARTIFACT] [--episodes 50]
                                    [--sample-seeds 0,1,2] [--vector 25] [--quick] [--fresh]

Trains nothing new when given (or when it finds committed) checkpoints and artifacts: checkpoints/<env>_lowdim
and checkpoints/<env>_cnn. When one is absent it builds a SMALL one under bench/out/dasip_assets/ and says so
in the report: scripted-expert demonstrations (policy.record), a short policy training run (policy.train) and
a CNN trained on the demonstration frames with their oracle phases as labels (classifiers.training).

Then, per task:
1. calibration (policy.runtime.calibrate) of the classifier's mapping on VALIDATION seeds 300000.. (never the
   test seeds), tolerance 2 success points, over a compact subset of the ablation grid (--grid compact;
   compact-euler adds an Euler last step to the ODE triples; ablation: all 72); --mapping or
   --no-calibrate skip it;
2. one rollout run (policy.runtime.run_rollouts) with the modes max (the artifact's own mapping's costliest
   triple, the paper's 100-step Heun SDE), min, adaptive (CNN, calibrated mapping), oracle labels (the same
   mapping), random labels and matched-NFE, on test seeds 100000.. for every inference seed.
Results are cached per step in bench/out/dasip_<env>_*.json (--fresh recomputes). Writes bench/out/dasip.json
and bench/out/dasip.md (tables + goal checks) and prints the markdown.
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

import numpy as np  # noqa: E402
import torch  # noqa: E402

from policy.runtime import (  # noqa: E402
    CalibrationConfig,
    ClassifierSpec,
    RolloutConfig,
    calibrate,
    paper_tables,
    plot_compute_along_episode,
    plot_success_vs_compute,
    run_rollouts,
    success_table,
    summarise,
    time_table,
)
from policy.triple import PAPER_MAPPING, most_expensive, parse_mapping  # noqa: E402

OUT = ROOT / "bench" / "out"
ASSETS = OUT / "dasip_assets"
# A subset of the ablation grid (bench/sip_ablation.py): every step count with Euler/Heun ODE (no last step)
# and Euler/Heun SDE with Tweedie's last step.
COMPACT_GRID = [f"{s}:{solver}:{mode}:{'none' if mode == 'ode' else 'tweedie'}"
                for s in (1, 5, 10, 25, 50, 100) for solver, mode in
                (("euler", "ode"), ("heun", "ode"), ("euler", "sde"), ("heun", "sde"))]
# The same with one Euler last step after the ODE triples too (and Euler ODE also without): a Heun corrector
# that evaluates a learned velocity at t = 0 itself leaves noise in the actions (docs/sip.md: 5:heun:ode:none
# 0/10 Push-T successes, 5:heun:ode:euler 10/10 with pusht_lowdim_v2), which the plain compact grid cannot avoid.
COMPACT_EULER_GRID = [t for s in (1, 5, 10, 25, 50, 100) for t in (
    f"{s}:euler:ode:none", f"{s}:euler:ode:euler", f"{s}:heun:ode:euler", f"{s}:euler:sde:tweedie",
    f"{s}:heun:sde:tweedie")]
# Only ODE triples with the Euler last step, Euler and Heun (10 triples: a short search when the floor is strict;
# the last step is what makes few-step Heun work on a learned velocity, docs/sip.md).
ODE_EULER_LAST_GRID = [f"{s}:{solver}:ode:euler" for s in (1, 5, 10, 25, 50) for solver in ("euler", "heun")]
GRIDS: dict[str, list[str] | None] = {"compact": COMPACT_GRID, "compact-euler": COMPACT_EULER_GRID,
                                      "ode-euler-last": ODE_EULER_LAST_GRID, "ablation": None}
FRAME_SIZE = {"pusht": 96, "lift": 84, "can": 84}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def progress_printer(label: str, every: float = 0.05):
    last = [-1.0]

    def report(fraction: float, message: str) -> None:
        if fraction - last[0] >= every or fraction >= 1.0:
            last[0] = fraction
            log(f"{label}: {100 * fraction:.0f}% {message}")
    return report


# ------------------------------------------------------------------------------------------------ assets


def demos(env: str, episodes: int, notes: list[str]) -> Path:
    import subprocess

    path = ASSETS / f"{env}_demos_{episodes}"
    if not path.exists():
        t0 = time.time()
        log(f"recording {episodes} {env} expert episodes with {FRAME_SIZE[env]} px frames")
        # in a child process: here a process that had recorded Lift (MuJoCo + OSMesa) segfaulted in libc later on
        code = ("import json, sys; from policy.record import record; "
                f"s = record({env!r}, {episodes}, {str(path)!r}, seed=0, image_size={FRAME_SIZE[env]}, progress=False);"
                " print(json.dumps([s.episodes, s.successes]))")
        out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, capture_output=True, text=True)
        n, k = json.loads(out.stdout.strip().splitlines()[-1])
        notes.append(f"{env}: recorded {n} scripted-expert episodes (seeds 0..{episodes - 1}, {k} successes) in "
                     f"{time.time() - t0:.0f} s")
    return path


def resolve_policy(env: str, given: str | None, args: argparse.Namespace, notes: list[str]) -> Path:
    if given:
        notes.append(f"{env}: policy checkpoint given: {given}")
        return Path(given)
    committed = ROOT / "checkpoints" / f"{env}_lowdim"
    if (committed / "config.json").is_file():
        notes.append(f"{env}: committed policy checkpoint {committed.relative_to(ROOT)}")
        return committed
    built = ASSETS / f"{env}_policy"
    if (built / "config.json").is_file():
        notes.append(f"{env}: NO committed checkpoint; using the small one this benchmark built earlier "
                     f"({built.relative_to(ROOT)}, see its train_log.json)")
        return built
    from policy.episodes import EpisodeStore
    from policy.train import TrainConfig, train

    data = demos(env, args.build_demos, notes)
    # about --build-steps optimiser steps of batch 256, whatever the demonstrations' length
    epochs = max(1, round(args.build_steps * 256 / EpisodeStore.open(data).n_steps))
    cfg = TrainConfig(epochs=epochs, checkpoint_every=epochs, policy={"down_dims": [32, 64, 128], "kernel_size": 5})
    log(f"training a small {env} policy: {epochs} epochs on {data.name}")
    t0 = time.time()
    res = train(data, built, cfg, progress=progress_printer(f"{env} policy training"))
    (built / "train_state.pt").unlink(missing_ok=True)
    write_text(built / "train_log.json", json.dumps({"data": str(data), "config": cfg.to_dict(),
                                                     "steps": res.steps, "final_loss": res.final_loss,
                                                     "seconds": res.elapsed_s}, indent=1))
    notes.append(f"{env}: NO committed checkpoint: BUILT a small one ({res.steps} training steps, "
                 f"{time.time() - t0:.0f} s, down_dims 32-64-128) at {built.relative_to(ROOT)}: expect low success")
    return built


def resolve_classifier(env: str, given: str | None, args: argparse.Namespace, notes: list[str]) -> Path:
    if given:
        notes.append(f"{env}: classifier artifact given: {given}")
        return Path(given)
    committed = ROOT / "checkpoints" / f"{env}_cnn"
    if (committed / "manifest.json").is_file():
        notes.append(f"{env}: committed classifier artifact {committed.relative_to(ROOT)}")
        return committed
    built = ASSETS / f"{env}_cnn"
    if (built / "manifest.json").is_file():
        notes.append(f"{env}: NO committed CNN artifact; using the one this benchmark built earlier "
                     f"({built.relative_to(ROOT)})")
        return built
    from classifiers.training import LabelledFrames, train_classifier
    from policy.episodes import EpisodeStore

    store = EpisodeStore.open(demos(env, args.build_demos, notes))
    letters = store.attrs.get("phase_letters", "INGSCE")
    phases = np.asarray(store.array("phase")[:])
    keep = np.arange(0, store.n_steps, args.cnn_every)  # neighbouring steps are near duplicates
    present = sorted({letters[i] for i in phases[keep]}, key=letters.index)
    classes = present
    labels = np.array([classes.index(letters[i]) for i in phases[keep]])
    images = np.asarray(store.array("img")[:])[keep]
    # episode-level split (train 70%, val 15%, test 15%) so no episode leaks across splits
    ep_of_step = np.zeros(store.n_steps, dtype=np.int64)
    for i in range(store.n_episodes):
        ep_of_step[store.episode_slice(i)] = i
    rng = np.random.default_rng(0)
    ep_split = rng.choice(["train", "val", "test"], size=store.n_episodes, p=[0.7, 0.15, 0.15])
    split = ep_split[ep_of_step[keep]]
    mapping = {c: PAPER_MAPPING[c] for c in classes}
    log(f"training a {env} CNN on {len(labels)} frames, classes {classes}")
    t0 = time.time()
    # balanced sampling alone: with the inverse-frequency loss weights on top, the majority class (Push-T's C,
    # hard to tell from N at 32 px) was under-weighted twice and never predicted (test accuracy 0.17)
    train_classifier(LabelledFrames(images, labels, split, classes, mapping),
                     built, kind="cnn", seed=0, epochs=40, patience=8,
                     latency_runs=50, device="cpu", image_size=args.cnn_size, class_weighting=False,
                     snapshot={"id": "oracle-phases", "hash": store.attrs.get("source", "expert demos"), "env": env})
    from classifiers.artifact import read_manifest

    acc = read_manifest(built).metrics["test"]["accuracy"]
    notes.append(f"{env}: NO committed CNN artifact: BUILT one ({args.cnn_size} px input) on {len(labels)} expert "
                 f"frames labelled with the oracle phase ({time.time() - t0:.0f} s, test accuracy {acc:.3f}) at "
                 f"{built.relative_to(ROOT)}")
    return built


def load_spec(path: Path) -> ClassifierSpec:
    from classifiers.artifact import load_artifact, read_manifest

    manifest = read_manifest(path)
    return ClassifierSpec("cnn", load_artifact(path), dict(manifest.mapping), source=str(path), kind=manifest.kind,
                          env=manifest.env, info={"mapping_version": manifest.mapping_version,
                                "test_accuracy": manifest.metrics.get("test", {}).get("accuracy")})


# ------------------------------------------------------------------------------------------------- steps


def cached(path: Path, key: dict[str, Any], fresh: bool, make) -> dict[str, Any]:
    if path.is_file() and not fresh:
        data = json.loads(path.read_text())
        if data.get("_key") == key:
            log(f"reusing {path.relative_to(ROOT)}")
            return data
    data = make()
    data["_key"] = key
    write_text(path, json.dumps(data) + "\n")
    return data


def run_env(env: str, args: argparse.Namespace, notes: list[str]) -> dict[str, Any]:
    ckpt = resolve_policy(env, args.ckpt if len(args.envs) == 1 else None, args, notes)
    art = resolve_classifier(env, args.classifier if len(args.envs) == 1 else None, args, notes)
    spec = load_spec(art)
    base = parse_mapping(spec.mapping)
    max_t = most_expensive(base)
    seeds = [int(s) for s in args.sample_seeds.split(",")]
    opts = {"smoothing": args.smoothing, "hold": args.hold, "confidence_threshold": args.confidence,
            "action_steps": args.action_steps}
    if args.escalate:  # only when given, so the cache keys of runs made before the option still match
        opts["escalate"] = args.escalate
        notes.append(f"{env}: escalation {args.escalate} -> the max triple (--escalate)")
    if args.action_steps is not None:
        notes.append(f"{env}: {args.action_steps} actions executed per policy call (--action-steps)")
    calib = None
    if args.mapping:
        mapping = json.loads(Path(args.mapping).read_text()) if Path(args.mapping).is_file() else json.loads(
            args.mapping)
        mapping = mapping.get("mapping", mapping)
        notes.append(f"{env}: mapping given: {mapping}")
    elif args.no_calibrate:
        mapping = dict(spec.mapping)
        notes.append(f"{env}: the artifact's own mapping (no calibration): {mapping}")
    else:
        key = {"ckpt": str(ckpt), "artifact": str(art), "seed": args.val_seed, "episodes": args.val_episodes,
               "tolerance": args.tolerance, "grid": args.grid, "sample_seeds": [seeds[0]], "vector": args.vector,
               "whole_mapping": "greedy back-off", **opts}  # older calibrations (no or coarse back-off) are not reused
        if args.min_share:  # a key without it still finds the calibrations made before the option existed
            key["min_share"] = args.min_share
        if args.margin_se:
            key["margin_se"] = args.margin_se
        key["backoff_slack"] = args.backoff_slack  # always: calibrations made before it had no slack

        journal = OUT / f"dasip_{env}_calibration.journal.jsonl"  # an interrupted run resumes from it
        if args.fresh:
            journal.unlink(missing_ok=True)

        def make_calibration() -> dict[str, Any]:
            log(f"{env}: calibrating on validation seeds {args.val_seed}..{args.val_seed + args.val_episodes - 1}")
            return calibrate(CalibrationConfig(
                env=env, grid=GRIDS[args.grid],
                seed=args.val_seed, episodes=args.val_episodes, inference_seeds=[seeds[0]], tolerance=args.tolerance,
                min_share=args.min_share, margin_se=args.margin_se, backoff_slack=args.backoff_slack,
                test_seed=args.seed, test_episodes=args.episodes, vector=args.vector,
                frame_size=FRAME_SIZE[env], **opts), str(ckpt), spec, journal=journal,
                progress=progress_printer(f"{env} calibration", every=0.0))

        calib = cached(OUT / f"dasip_{env}_calibration.json", key, args.fresh, make_calibration)
        mapping = calib["mapping"]
    spec_run = ClassifierSpec(spec.name, spec.classifier, mapping, source=spec.source, kind=spec.kind,
                              info=spec.info, env=spec.env)
    key = {"ckpt": str(ckpt), "artifact": str(art), "mapping": mapping, "max": str(max_t), "episodes": args.episodes,
           "seed": args.seed, "sample_seeds": seeds, "vector": args.vector, "modes": args.modes, **opts}

    def make_rollouts() -> dict[str, Any]:
        log(f"{env}: rollouts {args.modes} x {args.episodes} episodes x inference seeds {seeds}")
        return run_rollouts(RolloutConfig(
            env=env, modes=args.modes, episodes=args.episodes,
            seed=args.seed, inference_seeds=seeds, vector=args.vector, max_triple=str(max_t),
            frame_size=FRAME_SIZE[env], **opts), str(ckpt), [spec_run], progress=progress_printer(f"{env} rollouts"))

    result = cached(OUT / f"dasip_{env}_rollouts.json", key, args.fresh, make_rollouts)
    if args.with_artifact_mapping and mapping != spec.mapping:
        # the same classifier with its artifact's own (uncalibrated) mapping, on the same seeds, merged in
        def make_own() -> dict[str, Any]:
            log(f"{env}: adaptive with the artifact's own mapping")
            own = ClassifierSpec("cnn-own-mapping", spec.classifier, spec.mapping, source=spec.source, kind=spec.kind,
                                  env=spec.env)
            return run_rollouts(RolloutConfig(
                env=env, modes="adaptive", episodes=args.episodes,
                seed=args.seed, inference_seeds=seeds, vector=args.vector, max_triple=str(max_t),
                frame_size=FRAME_SIZE[env], **opts), str(ckpt), [own],
                progress=progress_printer(f"{env} own-mapping rollouts"))

        own = cached(OUT / f"dasip_{env}_own_mapping.json", {**key, "mapping": spec.mapping}, args.fresh, make_own)
        result["modes"]["adaptive:cnn-own-mapping"] = own["modes"]["adaptive:cnn-own-mapping"]
        result["order"].insert(result["order"].index("adaptive:cnn") + 1, "adaptive:cnn-own-mapping")
        result["summary"] = summarise(result)
    grouping = None
    if "adaptive:cnn" in result["modes"] and not args.no_grouping_check:
        def make_ungrouped() -> dict[str, Any]:
            log(f"{env}: adaptive again with one policy call per environment (grouping check)")
            r = run_rollouts(RolloutConfig(
                env=env, modes="adaptive", episodes=args.episodes,
                seed=args.seed, inference_seeds=seeds[:1], vector=args.vector, max_triple=str(max_t),
                frame_size=FRAME_SIZE[env], batched=False, record_phase=False, **opts), str(ckpt), [spec_run])
            return {"summary": r["summary"]["modes"]["adaptive:cnn"]}

        grouped = result["summary"]["modes"]["adaptive:cnn"]["per_seed"][0]
        ungrouped = cached(OUT / f"dasip_{env}_ungrouped.json", {**key, "sample_seeds": seeds[:1]}, args.fresh,
                           make_ungrouped)["summary"]["per_seed"][0]
        grouping = {"grouped_policy_s": grouped["policy_s_total"], "ungrouped_policy_s": ungrouped["policy_s_total"],
                    "grouped_success": grouped["success_rate"], "ungrouped_success": ungrouped["success_rate"],
                    "sample_seed": seeds[0]}
    plots = [str(plot_success_vs_compute(result, OUT / f"dasip_{env}_success_vs_compute.png").relative_to(ROOT))]
    if "adaptive:cnn" in result["modes"]:
        ep = max(result["modes"]["adaptive:cnn"]["episodes"], key=lambda e: (e["success"], e["calls"]))
        plots.append(str(plot_compute_along_episode(result, "adaptive:cnn", ep["seed"],
                                                    OUT / f"dasip_{env}_adaptive_steps.png",
                                                    ep["sample_seed"]).relative_to(ROOT)))
    return {"env": env, "ckpt": str(ckpt), "artifact": str(art), "base_mapping": spec.mapping,
            "classifier_test_accuracy": spec.info.get("test_accuracy"), "mapping": mapping,
            "max_triple": str(max_t), "calibration": calib, "plots": plots, "grouping": grouping, "result": result}


def goals(run: dict[str, Any]) -> list[str]:
    modes = run["result"]["summary"]["modes"]
    a = modes.get("adaptive:cnn")
    if a is None or "max" not in modes:
        return ["(goals need the max and adaptive modes)"]
    fold = a["fold_vs_max"]
    # success_diff_vs_max is 100 * (a - b) in floats: one episode of 50 below max gives -2.0000000000000036,
    # which must count as -2 points (the goal's boundary), so compare whole-episode differences rounded
    diff = round(a["success_diff_vs_max"], 6)
    lines = [
        f"- adaptive (CNN) NFE {fold['nfe']:.2f}x less than max (goal >= 5x): "
        f"{'met' if fold['nfe'] >= 5 else 'NOT met'}",
        f"- adaptive (CNN) compute (policy + classifier + frames, wall time) {fold['compute_s']:.2f}x less than max "
        f"(goal >= 5x): {'met' if fold['compute_s'] >= 5 else 'NOT met'}",
        f"- adaptive (CNN) success {100 * a['success_rate']:.1f}% vs max {100 * modes['max']['success_rate']:.1f}%: "
        f"{diff:+.1f} points (goal >= -2): {'met' if diff >= -2 else 'NOT met'}"
        f" (pooled 95% CI of adaptive {100 * a['success_ci95'][0]:.0f}-{100 * a['success_ci95'][1]:.0f}%)",
    ]
    paired = a.get("success_vs_max_paired")
    if paired:
        lo, hi = paired["ci95_points"]
        # the same episodes ran in both modes: the paired interval says whether the goal is settled either way
        verdict = ("settled: met" if lo >= -2 else "settled: not met" if hi < -2 else
                   "not settled by these episodes")
        lines.append(f"- paired on the same {paired['pairs']} episodes: adaptive won {paired['only_this']}, lost "
                     f"{paired['only_reference']} (McNemar p {paired['mcnemar_p']:.2g}); 95% CI of the difference "
                     f"{lo:+.1f} to {hi:+.1f} points: the -2 goal is {verdict}")
    if modes["max"]["success_rate"] < 0.2:
        lines.append(f"- CAVEAT: max succeeds in only {100 * modes['max']['success_rate']:.0f}% of episodes: the "
                     "checkpoint is too weak for the success goal to mean anything (any budget 'keeps' ~0%).")
    if "oracle" in modes:
        r = a["vs_oracle"]["compute_s"]
        lines.append(f"- adaptive compute / oracle-label compute = {r:.2f} (goal <= 1.5): "
                     f"{'met' if r <= 1.5 else 'NOT met'}; NFE ratio {a['vs_oracle']['nfe']:.2f}")
    return lines


def calibration_table(calib: dict[str, Any]) -> str:
    lines = [f"Calibration on validation seeds {calib['seeds']['validation'][0]}..{calib['seeds']['validation'][-1]}"
             f" (tolerance {100 * calib['tolerance']:.0f} points; all-max success "
             f"{100 * calib['baseline']['success_rate']:.0f}%"
             + (f"; margin {calib['margin_se']:g} SE: floor {100 * calib['floor']:.1f}% = "
                f"{calib['needed_successes']}/{calib['episodes_per_run']}" if calib.get("margin_se") else "")
             + (f"; back-off slack {calib['backoff_slack']} episode(s)" if "backoff_slack" in calib else "")
             + "):", "",
             "| Label | Base triple | Calls at max | Tried (NFE: successes / episodes run, pass or fail) | Chosen |",
             "|---|---|---:|---|---|"]
    for label, ev in calib["labels"].items():
        tried = ", ".join(f"{r['nfe']}: {r['n_success']}/{r['episodes']} {'pass' if r['within_tolerance'] else 'fail'}"
                          for r in ev["tried"]) or ("skipped: rare label" if ev.get("skipped") else "-")
        lines.append(f"| {label} | {ev['base']} | {ev['observed_calls']} | {tried} | {ev['chosen']} |")
    steps = calib.get("backoff") or []
    if steps:
        lines += ["", "Back-off (the whole mapping was below the floor), step by step:", "",
                  "| Round | Step | Successes | Verdict | Kept |", "|---:|---|---:|---|---|"]
    for step in steps:
        lines.append(f"| {step.get('round', '-')} | {step['label']} {step['from']} -> {step['to']} | "
                     f"{step['n_success']}/{step['episodes']} | {'pass' if step['passed'] else 'fail'} | "
                     f"{'yes' if step.get('kept', True) else 'no'} |")
    if calib.get("combined"):
        c = calib["combined"]
        lines += ["", f"Whole calibrated mapping on the validation seeds: success {100 * c['success_rate']:.0f}%, "
                      f"{c['nfe_per_call']:.1f} NFE per call."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="pusht", help="pusht, lift or pusht,lift")
    ap.add_argument("--ckpt", help="policy checkpoint (single env only)")
    ap.add_argument("--classifier", help="classifier artifact (single env only)")
    ap.add_argument("--modes", default="max,min,adaptive,oracle,random,matched")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=100000)
    ap.add_argument("--sample-seeds", default="0,1,2")
    ap.add_argument("--vector", type=int, default=25)
    ap.add_argument("--val-seed", type=int, default=300000)
    ap.add_argument("--val-episodes", type=int, default=50)
    ap.add_argument("--tolerance", type=float, default=0.02)
    ap.add_argument("--min-share", type=float, default=0.0,
                    help="labels under this share of the all-max calls skip their calibration search")
    ap.add_argument("--margin-se", type=float, default=0.0,
                    help="calibration floor raised by this many standard errors of a success-rate difference")
    ap.add_argument("--backoff-slack", type=int, default=1,
                    help="episodes a costlier back-off step must win back beyond the cheaper steps' best")
    ap.add_argument("--grid", choices=tuple(GRIDS), default="compact")
    ap.add_argument("--mapping", help="use this mapping (JSON or file) instead of calibrating")
    ap.add_argument("--no-calibrate", action="store_true", help="use the artifact's own mapping")
    ap.add_argument("--smoothing", default="none")
    ap.add_argument("--hold", type=int, default=2)
    ap.add_argument("--confidence", type=float, default=None)
    ap.add_argument("--escalate", help="LABEL:N[,...]: a label kept more than N control steps in a row gets the max "
                    "triple (the adaptive modes and the calibration; docs/runtime.md)")
    ap.add_argument("--action-steps", type=int, default=None,
                    help="actions executed per policy call (default: each checkpoint's n_action_steps)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--build-demos", type=int, default=100)
    ap.add_argument("--cnn-size", type=int, default=32, help="input size of a CNN built here (multiple of 8)")
    ap.add_argument("--cnn-every", type=int, default=2, help="a CNN built here sees every k-th demo frame")
    ap.add_argument("--build-steps", type=int, default=3000, help="optimiser steps of a policy built here")
    ap.add_argument("--with-artifact-mapping", action="store_true",
                    help="also run adaptive with the artifact's own (uncalibrated) mapping")
    ap.add_argument("--no-grouping-check", action="store_true", help="skip the ungrouped adaptive run")
    ap.add_argument("--quick", action="store_true", help="10 episodes, one inference seed, 10 validation episodes")
    ap.add_argument("--fresh", action="store_true", help="recompute cached calibration and rollouts")
    args = ap.parse_args()
    args.envs = [e.strip() for e in args.env.split(",") if e.strip()]
    if args.quick:
        args.episodes, args.val_episodes, args.sample_seeds = 10, 10, args.sample_seeds.split(",")[0]
        args.vector = min(args.vector, 10)
    torch.set_num_threads(args.threads)
    OUT.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    runs = []
    t0 = time.time()
    for env in args.envs:
        try:
            runs.append(run_env(env, args, notes))
        except Exception as exc:  # one task failing (no checkpoint for Lift ...) still reports the other
            notes.append(f"{env}: not run: {type(exc).__name__}: {exc}")
            log(notes[-1])
    load = os.getloadavg()
    head = (f"DASIP benchmark: modes {args.modes}, {args.episodes} test episodes on seeds {args.seed}.."
            f"{args.seed + args.episodes - 1} per inference seed ({args.sample_seeds}), {args.vector} environments "
            f"side by side (grouped batched policy calls), {args.threads} torch thread(s), CPU; load average at the "
            f"end {load[0]:.1f} (2 shared cores). Compute = policy + classifier + classifier-frame rendering wall "
            f"time, summed over the episodes of one inference seed; ± is the spread (sd) across inference seeds.")
    md = [f"# DASIP benchmark\n\n`{' '.join(['.venv/bin/python', 'bench/dasip.py', *sys.argv[1:]])}`\n", head, "",
          "Assets:", *[f"- {n}" for n in notes], ""]
    if runs:
        md += [paper_tables([r["result"] for r in runs]), ""]
    for r in runs:
        res = r["result"]
        md += [f"## {r['env']}", "", f"Checkpoint `{r['ckpt']}`, classifier `{r['artifact']}` (test accuracy "
               f"{r['classifier_test_accuracy']}), max triple `{r['max_triple']}`; mapping used by adaptive, oracle "
               f"and random: `{json.dumps(r['mapping'])}`.", ""]
        if r["calibration"]:
            md += [calibration_table(r["calibration"]), ""]
        md += ["Computation time:", "", time_table(res), "Success:", "", success_table(res), "Goals:", "",
               *goals(r), ""]
        if r["grouping"]:
            g = r["grouping"]
            md += [f"Batched grouping (adaptive, inference seed {g['sample_seed']}): policy time "
                   f"{g['grouped_policy_s']:.2f} s with one batched call per triple group vs "
                   f"{g['ungrouped_policy_s']:.2f} s with one call per environment "
                   f"({g['ungrouped_policy_s'] / max(g['grouped_policy_s'], 1e-9):.2f}x); success "
                   f"{100 * g['grouped_success']:.0f}% vs {100 * g['ungrouped_success']:.0f}% (same per-episode "
                   "noise; float32 rounding of batched calls may still move a trajectory).", ""]
        md += ["Plots: " + ", ".join(f"`{p}`" for p in r["plots"]), ""]
    md.append(f"Total benchmark wall time {time.time() - t0:.0f} s.")
    text = "\n".join(md) + "\n"
    summary = [{k: v for k, v in r.items() if k != "result"} | {"summary": r["result"]["summary"],
                                                                 "goals": goals(r)} for r in runs]
    write_text(OUT / "dasip.json", json.dumps({"command": sys.argv, "notes": notes, "runs": summary}, indent=1) + "\n")
    write_text(OUT / "dasip.md", text)
    print(text)


if __name__ == "__main__":
    main()
