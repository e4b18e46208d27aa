"""Difficulty CNN recipes on recorded task frames against the majority baseline, and the committed artifacts.

    .venv/bin/python bench/classifier_study.py [--pusht-episodes 48] [--lift-episodes 40] [--seeds 0,1]
                                               [--only REGEX] [--full] [--list] [--table-only]
                                               [--export] [--export-max-size 32]

Data: the scripted experts record Push-T and Lift episodes (policy.record.record, episode i uses seed i; cached
under bench/out/classifier_study/data/) with frames rendered the way the policy runtime renders the
classifier's frame (policy/envs render, bench/dasip.py FRAME_SIZE: Push-T 96 px, Lift 84 px), so there is no
train/test shift. Frames: every 5th step of Push-T (10 Hz, ~150 steps) and every 2nd of Lift (20 Hz, ~40
steps), plus the adaptive picks of policy.episodes.extract.extract_frames, as the labelling app would take
them. Labels are the oracle's phases recomputed from the stored simulator state (so a cached recording follows
the current oracle), or for comparison the "legacy" rules (Push-T: contact = a gap of 1 px, no bridging;
Lift: grabbing starts at the close command). Episodes are split once (seeded): 25 % test, 15 % validation
(early stopping), the rest train; every configuration sees the same test episodes.

Each configuration is trained with classifiers.training.train_classifier for the first `seeds` of --seeds.
Reported per configuration (mean over seeds, with the spread): test accuracy, the majority-class baseline of
the same split, validation accuracy, balanced accuracy (mean recall over the classes present), macro F1,
recall per class, epochs run, seconds per run, artifact size. The default set is sized to finish in about 20
minutes on one thread of this shared machine (recording included, load average 2-3.6 on 2 cores): the recipe
rows (paper, default, prior correction; 2 seeds), the legacy labels and ResNet-18 on Lift. --full adds the
secondary rows (paper + prior correction, no balancing), the costly ones (64 px and 96 px inputs, ResNet-18
on Push-T), about 25 minutes more, and the noise rows: the committed recipe with the paper's noise study
(Gaussian noise of sigma 0, 0.05, 0.15, 0.3, 2 on the test frames) beside the same recipe trained with noise
augmentation (TrainParams.noise_augment), reported in a second table (`--full --only noise` runs just them).

--export copies, for each task, the run with the best VALIDATION accuracy among the CNN configurations on
oracle labels whose input is at most --export-max-size px (never chosen by test accuracy) to
checkpoints/<task>_cnn (atomically), with the paper's label -> triple mapping (policy.triple.PAPER_MAPPING).

Runs are cached one file each in bench/out/classifier_study/runs/ (their artifacts in .../artifacts/; a rerun
trains only what is missing). Writes bench/out/classifier_study.json and bench/out/classifier_study.md and
prints the table.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from policy.envs import oracle, unpack_privileged  # noqa: E402
from policy.triple import PAPER_MAPPING  # noqa: E402

OUT = ROOT / "bench" / "out"
WORK = OUT / "classifier_study"
CHECKPOINTS = ROOT / "checkpoints"
CLASSES = {"pusht": ["I", "N", "C", "E"], "lift": ["I", "N", "G", "E"]}
FRAME_SIZE = {"pusht": 96, "lift": 84}  # what the runtime renders for the classifier (bench/dasip.py)
EVERY = {"pusht": 5, "lift": 2}  # frame stride: Lift episodes are short (~40 steps at 20 Hz)


# ------------------------------------------------------------------------------------------------ labels


def legacy_letters(task: str, sim: np.ndarray) -> str:
    """The oracle before this study: Push-T contact at a 1 px gap and no bridging; Lift grabbing from the
    close command (or both pads touching) only."""
    raw = []
    for vec in sim:
        p = unpack_privileged(task, vec)
        if task == "pusht":
            gap = float(p["gap"][0])
            raw.append("E" if p["coverage"][0] > 0.95 else "C" if gap <= 1.0 else "N" if gap <= 40.0 else "I")
        else:
            dist = float(np.linalg.norm(p["eef_pos"] - p["obj_pos"]))
            grab = p["grasp"][0] > 0.5 or (p["gripper_cmd"][0] > 0 and dist < 0.03)
            raw.append("E" if p["success"][0] > 0.5 else "G" if grab else "N" if dist <= 0.10 else "I")
    return oracle.smooth(raw, 4, bridge=0)


def oracle_signature() -> str:
    names = sorted(k for k in vars(oracle) if k.isupper() and isinstance(getattr(oracle, k), int | float | str))
    return hashlib.sha256(json.dumps({k: getattr(oracle, k) for k in names}).encode()).hexdigest()[:10]


# ------------------------------------------------------------------------------------------------ data


def dataset(task: str, episodes: int) -> Path:
    import subprocess

    path = WORK / "data" / f"{task}-{episodes}ep-{FRAME_SIZE[task]}px"
    if not (path / ".zattrs").exists() and not (path / "zarr.json").exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        print(f"recording {episodes} {task} episodes at {FRAME_SIZE[task]} px into {path} ...", flush=True)
        t0 = time.perf_counter()
        # in a child process: a process that rendered Lift through OSMesa segfaulted later on (bench/dasip.py)
        code = ("import sys; from policy.record import record; "
                "record(sys.argv[1], int(sys.argv[2]), sys.argv[3], seed=0, image_size=int(sys.argv[4]), "
                "progress=False)")
        subprocess.run([sys.executable, "-c", code, task, str(episodes), str(path), str(FRAME_SIZE[task])],
                       cwd=ROOT, check=True)
        print(f"  {time.perf_counter() - t0:.0f} s", flush=True)
    return path


@dataclass
class Frames:
    task: str
    images: np.ndarray  # (N, S, S, 3) uint8, S = FRAME_SIZE[task]
    episode: np.ndarray  # (N,) episode index of each frame
    reason: list[str]
    labels: dict[str, np.ndarray]  # "oracle" / "legacy" -> (N,) letters
    n_episodes: int
    data_id: str


def load_frames(task: str, episodes: int) -> Frames:
    from policy.episodes import EpisodeStore
    from policy.episodes.extract import extract_frames

    path = dataset(task, episodes)
    store = EpisodeStore.open(path)
    picks = extract_frames(store, every=EVERY[task], adaptive=True)
    sim = np.asarray(store.array("sim_state")[:])
    per_episode = {}
    for i in range(store.n_episodes):
        seq = sim[store.episode_slice(i)]
        per_episode[i] = {"oracle": oracle.label(task, seq), "legacy": legacy_letters(task, seq)}
    img = store.array("img")
    starts = [store.episode_slice(i).start for i in range(store.n_episodes)]
    images = np.stack([np.asarray(img[starts[p.episode] + p.index]) for p in picks])
    letters = {k: np.array([per_episode[p.episode][k][p.index] for p in picks]) for k in ("oracle", "legacy")}
    data_id = f"{path.name}-every{EVERY[task]}-{oracle_signature()}"
    return Frames(task, images, np.array([p.episode for p in picks]), [p.reason for p in picks], letters,
                  store.n_episodes, data_id)


def episode_split(n_episodes: int, seed: int = 0) -> dict[str, list[int]]:
    order = np.random.default_rng(seed).permutation(n_episodes).tolist()
    n_test, n_val = round(0.25 * n_episodes), max(1, round(0.15 * n_episodes))
    return {"test": sorted(order[:n_test]), "val": sorted(order[n_test:n_test + n_val]),
            "train": order[n_test + n_val:]}  # train keeps the shuffled order: a prefix is a random subset


# ------------------------------------------------------------------------------------------------ configurations


@dataclass(frozen=True)
class Config:
    name: str
    section: str
    task: str
    labels: str = "oracle"
    kind: str = "cnn"
    params: tuple[tuple[str, Any], ...] = ()
    seeds: int = 1  # how many of --seeds
    full: bool = False  # only with --full
    note: str = ""

    def overrides(self) -> dict[str, Any]:
        # explicit, so a change of train_classifier's defaults never changes what a cached run means
        return {"balanced_sampling": True, "class_weighting": False, "prior_correction": False, "equalize": True,
                "monitor": "val_loss", **dict(self.params)}

    def size(self) -> int:
        return int(self.overrides().get("image_size") or (96 if self.kind == "resnet18" else 32))

    def recipe(self) -> str:
        p = self.overrides()
        bal = {(True, True): "sampling+weights (paper)", (True, False): "sampling (default)",
               (False, True): "weights", (False, False): "none"}[(p["balanced_sampling"], p["class_weighting"])]
        bits = [f"{self.kind} {self.size()} px", f"balance {bal}"]
        if p["prior_correction"]:
            bits.append("prior correction")
        if not p["equalize"]:
            bits.append("no equalise")
        if p["monitor"] != "val_loss":
            bits.append(f"monitor {p['monitor']}")
        if p.get("augment") is False:
            bits.append("no augmentation")
        if "epochs" in p:
            bits.append(f"epochs {p['epochs']}/{p.get('patience', 15)}")
        if p.get("noise_augment"):
            bits.append(f"noise augmentation sigma <= {p['noise_augment']:g}")
        return ", ".join(bits)


PAPER = (("balanced_sampling", True), ("class_weighting", True))  # PRESETS["paper"]
SAMPLING = (("balanced_sampling", True), ("class_weighting", False))  # TrainParams' default
NONE = (("balanced_sampling", False), ("class_weighting", False))
PRIOR = (("prior_correction", True),)
NOISE_STUDY = (("noise_robustness", True),)  # the paper's sigmas on the test frames


def configs() -> list[Config]:
    """The default set: about 20 minutes on one thread here (two seeds where a recommendation rests on the
    row); --full adds the secondary and the costly rows."""
    c: list[Config] = []
    for task, tag in (("pusht", "P"), ("lift", "L")):
        c += [
            Config(f"{tag}-paper", "recipe", task, params=PAPER, seeds=2,
                   note="the appendix recipe: both balancing corrections"),
            Config(f"{tag}-default", "recipe", task, params=SAMPLING, seeds=2, note="TrainParams' default"),
            Config(f"{tag}-prior", "recipe", task, params=SAMPLING + PRIOR, seeds=2),
            Config(f"{tag}-paper-prior", "recipe", task, params=PAPER + PRIOR, full=True),
            Config(f"{tag}-none", "recipe", task, params=NONE, full=True),
            Config(f"{tag}-legacy-prior", "labels", task, "legacy", params=SAMPLING + PRIOR,
                   note="the oracle before this work (1 px contact / grab from the close command)"),
            Config(f"{tag}-prior-64", "input", task, params=SAMPLING + PRIOR + (("image_size", 64),), full=True),
            Config(f"{tag}-resnet18-64", "network", task, kind="resnet18", full=task == "pusht",
                   params=SAMPLING + PRIOR + (("image_size", 64), ("epochs", 10), ("patience", 4))),
            # sensor noise: the committed recipe with the noise study, then trained with noise augmentation
            Config(f"{tag}-prior-noise", "noise", task, params=SAMPLING + PRIOR + NOISE_STUDY, seeds=2, full=True,
                   note="the committed recipe, with the noise study"),
            Config(f"{tag}-prior-noiseaug", "noise", task, seeds=2, full=True,
                   params=SAMPLING + PRIOR + NOISE_STUDY + (("noise_augment", 0.3),),
                   note="trained with noise on half the frames, sigma uniform in [0, 0.3]"),
            Config(f"{tag}-prior-noiseaug-0.1", "noise", task, seeds=2, full=True,
                   params=SAMPLING + PRIOR + NOISE_STUDY + (("noise_augment", 0.1),),
                   note="the same with sigma uniform in [0, 0.1]"),
        ]
    c += [
        # Push-T's disk is ~1 px at 32 px; at its native 96 px it is ~6 px
        Config("P-prior-96", "input", "pusht", params=SAMPLING + PRIOR + (("image_size", 96),), full=True),
    ]
    return c


# ------------------------------------------------------------------------------------------------ running


def run_key(cfg: Config, seed: int, frames: Frames) -> str:
    blob = json.dumps({"cfg": asdict(cfg) | {"name": None, "section": None, "note": None, "seeds": None,
                                             "full": None},
                       "seed": seed, "data": frames.data_id}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _cost(cfg: Config) -> float:
    return (cfg.size() / 32) ** 2 * (20 if cfg.kind == "resnet18" else 1)


def _split_of(frames: Frames, split_eps: dict[str, list[int]]) -> np.ndarray:
    where = {e: s for s, eps in split_eps.items() for e in eps}
    return np.array([where[int(e)] for e in frames.episode])


def train_once(cfg: Config, seed: int, frames: Frames, split_eps: dict[str, list[int]], key: str) -> dict[str, Any]:
    from classifiers.artifact import read_manifest
    from classifiers.training import LabelledFrames, train_classifier

    split = _split_of(frames, split_eps)
    classes = CLASSES[cfg.task]
    letters = frames.labels[cfg.labels]
    targets = np.array([classes.index(ch) for ch in letters])
    label_hash = hashlib.sha256(("".join(letters) + "".join(split)).encode()).hexdigest()[:16]
    dest = WORK / "artifacts" / key
    shutil.rmtree(dest, ignore_errors=True)  # a run killed before its result was written left no record
    t0 = time.perf_counter()
    data = LabelledFrames(frames.images, targets, split, classes, {k: PAPER_MAPPING[k] for k in classes})
    train_classifier(data, dest,
                     kind=cfg.kind, seed=seed, latency_runs=50, device="cpu",
                     snapshot={"id": f"oracle-{cfg.labels}:{frames.data_id}", "hash": label_hash, "env": cfg.task},
                     **cfg.overrides())
    seconds = time.perf_counter() - t0
    manifest = read_manifest(dest)
    history = json.loads((dest / "history.json").read_text())["history"]
    m = manifest.metrics
    return {
        "config": cfg.name, "seed": seed, "seconds": round(seconds, 1), "artifact": str(dest.relative_to(ROOT)),
        "artifact_bytes": sum(f.stat().st_size for f in dest.iterdir()),
        "n": {s: int((split == s).sum()) for s in ("train", "val", "test")},
        "train_class_counts": {c: int(((split == "train") & (letters == c)).sum()) for c in classes},
        "accuracy": m["test"]["accuracy"], "balanced_accuracy": m["test"]["balanced_accuracy"],
        "macro_f1": m["test"]["macro_f1"], "baseline": m["baseline"], "val": m["val"],
        "recall": {k: v["recall"] for k, v in m["test"]["per_class"].items()},
        "confusion_matrix": m["test"]["confusion_matrix"], "training": m["training"], "latency": m["latency"],
        "noise_robustness": m.get("noise_robustness"),
        "history": [{k: h[k] for k in ("epoch", "train_loss", "val_loss", "val_accuracy", "val_balanced_accuracy")}
                    for h in history],
    }


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------------------ report


def _mean_sd(values: list[float]) -> str:
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{np.mean(values):.3f} ± {np.std(values):.3f}"


def summarize(cfg: Config, runs: list[dict[str, Any]]) -> dict[str, Any]:
    classes = CLASSES[cfg.task]
    return {
        "config": cfg.name, "section": cfg.section, "task": cfg.task, "labels": cfg.labels, "kind": cfg.kind,
        "image_size": cfg.size(), "recipe": cfg.recipe(), "note": cfg.note, "seeds": [r["seed"] for r in runs],
        "n": runs[0]["n"] if runs else None,
        "train_class_counts": runs[0]["train_class_counts"] if runs else None,
        "accuracy": [r["accuracy"] for r in runs], "balanced_accuracy": [r["balanced_accuracy"] for r in runs],
        "macro_f1": [r["macro_f1"] for r in runs], "val_accuracy": [r["val"]["accuracy"] for r in runs],
        "baseline": runs[0]["baseline"]["accuracy"] if runs else None,
        "recall": {c: [r["recall"].get(c) for r in runs] for c in classes},
        "epochs": [r["training"]["epochs_run"] for r in runs], "seconds": [r["seconds"] for r in runs],
        "artifact_mb": round(runs[0]["artifact_bytes"] / 1e6, 1) if runs else None,
        "latency_ms": runs[0]["latency"]["median_ms"] if runs else None,
        "confusion_sum": (np.sum([r["confusion_matrix"]["matrix"] for r in runs], axis=0).tolist() if runs
                          else None),
        "confusion_labels": runs[0]["confusion_matrix"]["labels"] if runs else None,
        "noise": _noise_means(runs),
    }


def _noise_means(runs: list[dict[str, Any]]) -> dict[str, list[float]] | None:
    """sigma -> test accuracies over the runs (None: the configuration ran no noise study)."""
    studies = [r.get("noise_robustness") for r in runs]
    if not runs or any(st is None for st in studies):
        return None
    out: dict[str, list[float]] = {}
    for st in studies:
        for row in st["rows"]:
            if row["accuracy"] is not None:
                out.setdefault(f"{row['sigma']:g}", []).append(row["accuracy"])
    return out


def markdown(rows: list[dict[str, Any]], meta: dict[str, Any], exported: dict[str, Any]) -> str:
    lines = [
        "| config | recipe | labels | seeds | test accuracy | majority | val accuracy | balanced acc. | macro F1 | "
        "recall per class | epochs | s / run | MB | ms / frame |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if not r["accuracy"]:
            continue
        recall = " ".join(f"{c} {np.mean([v for v in vals if v is not None]):.2f}" for c, vals in r["recall"].items()
                          if any(v is not None for v in vals))
        lines.append(
            f"| {r['config']} | {r['recipe']} | {r['labels']} | {len(r['seeds'])} | {_mean_sd(r['accuracy'])} | "
            f"{r['baseline']:.3f} | {_mean_sd(r['val_accuracy'])} | {_mean_sd(r['balanced_accuracy'])} | "
            f"{_mean_sd(r['macro_f1'])} | {recall} | {np.mean(r['epochs']):.0f} | {np.mean(r['seconds']):.0f} | "
            f"{r['artifact_mb']} | {r['latency_ms']:.2f} |")
    noisy = [r for r in rows if r["accuracy"] and r.get("noise")]
    if noisy:
        sigmas = sorted({k for r in noisy for k in r["noise"]}, key=float)
        lines += ["", "Noise robustness: test accuracy with Gaussian noise of sigma (on [0, 1] frames at the stored "
                  "size, seed 42) added before the preprocessing, mean ± sd over seeds:", "",
                  "| config | recipe | seeds | " + " | ".join(f"sigma {k}" for k in sigmas) + " |",
                  "|---|---|---|" + "---|" * len(sigmas)]
        for r in noisy:
            lines.append(f"| {r['config']} | {r['recipe']} | {len(r['seeds'])} | "
                         + " | ".join(_mean_sd(r["noise"].get(k, [])) for k in sigmas) + " |")
    lines.append("")
    lines.append(f"Data: {meta['data']}. Label shares (oracle) {meta['label_share']}. One thread; load average at the "
                 f"start {meta['load_start']}, at the end {meta['load_end']} (2 shared cores). Accuracy etc.: mean ± "
                 "standard deviation over seeds, on the test episodes; majority: the most common training label's "
                 "accuracy on them; val accuracy: the validation episodes (early stopping, and the export's choice).")
    for task, e in exported.items():
        lines.append(f"\nExported {task}: {e['config']} seed {e['seed']} (best validation accuracy "
                     f"{e['val_accuracy']:.3f}) -> {e['path']}: test accuracy {e['accuracy']:.3f} vs majority "
                     f"{e['baseline']:.3f}.")
    return "\n".join(lines) + "\n"


def frame_grid(frames: dict[str, Frames], path: Path) -> None:
    """Frames per class as the classifiers see them: native size, 32 px, 32 px equalised, 64 px equalised."""
    import cv2
    import torch

    from classifiers.preprocess import prepare

    rows = []
    rng = np.random.default_rng(0)
    for task, fr in frames.items():
        for letter in CLASSES[task]:
            idx = np.flatnonzero(fr.labels["oracle"] == letter)
            if len(idx) == 0:
                continue
            pick = np.sort(rng.choice(idx, min(8, len(idx)), replace=False))
            ims = fr.images[pick]

            def up(x: torch.Tensor) -> np.ndarray:
                return np.stack([cv2.resize(a, (96, 96), interpolation=cv2.INTER_NEAREST)
                                 for a in x.permute(0, 2, 3, 1).numpy()])

            for variant in (up(prepare(ims, ims.shape[1], False)), up(prepare(ims, 32, False)),
                            up(prepare(ims, 32, True)), up(prepare(ims, 64, True))):
                tiles = [np.pad(a, ((2, 2), (2, 2), (0, 0))) for a in variant]
                tiles += [np.zeros_like(tiles[0])] * (8 - len(tiles))
                row = np.concatenate(tiles, axis=1)
                label = np.zeros((row.shape[0], 60, 3), np.uint8)
                cv2.putText(label, f"{task[0]}{letter}", (4, 60), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
                rows.append(np.concatenate([label, row], axis=1))
    cv2.imwrite(str(path), np.concatenate(rows, axis=0)[..., ::-1])


def export_best(task: str, cfgs: list[Config], runs: dict[str, list[dict[str, Any]]], max_size: int) -> dict[str, Any]:
    """Copy the run with the best validation accuracy (CNN, oracle labels, input <= max_size) to
    checkpoints/<task>_cnn, atomically (a temporary folder beside it, then a rename)."""
    from classifiers.artifact import load_artifact, read_manifest

    pool = [(r["val"]["accuracy"], -c.size(), c, r) for c in cfgs if c.task == task and c.kind == "cnn"
            and c.labels == "oracle" and c.size() <= max_size for r in runs.get(c.name, [])]
    if not pool:
        raise SystemExit(f"error: --export: no finished {task} CNN run on oracle labels at <= {max_size} px")
    _, _, cfg, run = max(pool, key=lambda t: (t[0], t[1]))  # ties: the smaller input
    src = ROOT / run["artifact"]
    dest = CHECKPOINTS / f"{task}_cnn"
    tmp = CHECKPOINTS / f".{task}_cnn.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    read_manifest(tmp)  # hashes verified before it replaces anything
    old = CHECKPOINTS / f".{task}_cnn.old-{os.getpid()}"
    if dest.exists():
        os.replace(dest, old)
    os.replace(tmp, dest)
    shutil.rmtree(old, ignore_errors=True)
    clf = load_artifact(dest)  # what bench/dasip.py does with it
    probe = clf.predict(np.zeros((1, FRAME_SIZE[task], FRAME_SIZE[task], 3), np.uint8))
    assert probe.shape == (1, len(CLASSES[task]))
    return {"config": cfg.name, "recipe": cfg.recipe(), "seed": run["seed"], "val_accuracy": run["val"]["accuracy"],
            "accuracy": run["accuracy"], "baseline": run["baseline"]["accuracy"],
            "balanced_accuracy": run["balanced_accuracy"], "path": str(dest.relative_to(ROOT)),
            "classes": list(clf.classes), "mapping": dict(clf.mapping), "n": run["n"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pusht-episodes", type=int, default=48)
    ap.add_argument("--lift-episodes", type=int, default=40)
    ap.add_argument("--seeds", default="0,1", help="comma-separated; a configuration uses its first `seeds`")
    ap.add_argument("--only", default="", help="regex on configuration names")
    ap.add_argument("--full", action="store_true", help="also the secondary and costly rows (96 px, ResNet-18)")
    ap.add_argument("--list", action="store_true", help="list the configurations and exit")
    ap.add_argument("--table-only", action="store_true", help="train nothing; write the table of cached runs")
    ap.add_argument("--export", action="store_true", help="copy each task's best-on-validation CNN to checkpoints/")
    ap.add_argument("--export-max-size", type=int, default=32,
                    help="largest CNN input (px) --export may pick (32: the paper's, a 2.6 MB artifact)")
    args = ap.parse_args()
    try:
        seeds = [int(v) for v in args.seeds.split(",") if v.strip()]
        re.compile(args.only)
    except (ValueError, re.error) as exc:
        raise SystemExit(f"error: bad --seeds or --only: {exc}") from None
    if not seeds or min(args.pusht_episodes, args.lift_episodes) < 8:
        raise SystemExit("error: need at least one seed and 8 episodes per task")

    import torch

    torch.set_num_threads(1)
    cfgs = [c for c in configs() if re.search(args.only, c.name) and (args.full or not c.full)]
    if args.list:
        for c in cfgs:
            print(f"{c.name:18s} {c.section:8s} {c.task:6s} {c.labels:7s} seeds {c.seeds}  {c.recipe()}")
        return
    load_start = [round(v, 2) for v in os.getloadavg()]
    (WORK / "runs").mkdir(parents=True, exist_ok=True)
    episodes = {"pusht": args.pusht_episodes, "lift": args.lift_episodes}
    frames = {t: load_frames(t, episodes[t]) for t in sorted({c.task for c in cfgs})}
    splits = {t: episode_split(f.n_episodes) for t, f in frames.items()}
    n_seeds = {c.name: min(c.seeds, len(seeds)) for c in cfgs}

    todo = []
    for c in cfgs:
        for rank, seed in enumerate(seeds[: n_seeds[c.name]]):
            key = run_key(c, seed, frames[c.task])
            if not (WORK / "runs" / f"{key}.json").exists():
                todo.append((rank, _cost(c), c, seed, key))
    # every configuration's first seed before any second one, cheap before dear: a partial study is a table
    todo.sort(key=lambda t: (t[0], t[1]))
    if not args.table_only:
        print(f"{len(todo)} runs to train", flush=True)
        for k, (_, _, c, seed, key) in enumerate(todo):
            print(f"[{k + 1}/{len(todo)}] {c.name} seed {seed}: {c.recipe()} ...", flush=True)
            result = train_once(c, seed, frames[c.task], splits[c.task], key)
            _write_atomic(WORK / "runs" / f"{key}.json", json.dumps(result))
            print(f"    accuracy {result['accuracy']:.3f} (majority {result['baseline']['accuracy']:.3f}), val "
                  f"{result['val']['accuracy']:.3f}, balanced {result['balanced_accuracy']:.3f}, "
                  f"{result['training']['epochs_run']} epochs, {result['seconds']:.0f} s", flush=True)

    runs: dict[str, list[dict[str, Any]]] = {}
    for c in cfgs:
        for seed in seeds[: n_seeds[c.name]]:
            f = WORK / "runs" / f"{run_key(c, seed, frames[c.task])}.json"
            if f.exists():
                runs.setdefault(c.name, []).append(json.loads(f.read_text()))
    rows = [summarize(c, runs.get(c.name, [])) for c in cfgs]
    exported = {t: export_best(t, cfgs, runs, args.export_max_size) for t in frames} if args.export else {}
    meta = {
        "data": "; ".join(f"{t}: {f.n_episodes} expert episodes at {FRAME_SIZE[t]} px, {len(f.images)} frames "
                          f"(every {EVERY[t]} steps + adaptive picks), split by episode "
                          f"{', '.join(f'{k} {len(v)}' for k, v in splits[t].items())}"
                          for t, f in frames.items()),
        "label_share": {t: {c: round(float((f.labels["oracle"] == c).mean()), 3) for c in CLASSES[t]}
                        for t, f in frames.items()},
        "label_balance": {t: {lab: {c: int((f.labels[lab] == c).sum()) for c in CLASSES[t]} for lab in f.labels}
                          for t, f in frames.items()},
        "load_start": load_start, "load_end": [round(v, 2) for v in os.getloadavg()], "threads": 1,
        "command": " ".join(["bench/classifier_study.py", *sys.argv[1:]]),
        "oracle": {k: getattr(oracle, k) for k in dir(oracle) if k.isupper()},
    }
    md = markdown(rows, meta, exported)
    OUT.mkdir(exist_ok=True)
    _write_atomic(OUT / "classifier_study.json", json.dumps({"meta": meta, "rows": rows, "runs": runs,
                                                            "exported": exported}, indent=1))
    _write_atomic(OUT / "classifier_study.md", md)
    frame_grid(frames, OUT / "classifier_study_frames.png")
    print(md)


if __name__ == "__main__":
    main()
