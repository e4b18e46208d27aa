"""Benchmark of the VLM difficulty classifiers: accuracy and latency per frame of few-shot prompting with 1, 2 and
3 exemplars per category (the paper's few-shot table) and of a LoRA fine-tuned classifier.

    .venv/bin/python bench/vlm.py [--model DIR] [--data FILE.npz] [--episodes 6] [--every 6]
                                  [--shots 1,2,3] [--lora-epochs 12] [--lora-lr 2e-5] [--threads 1]

Model: --model, else DASIP_VLM_PATH, else a tiny random Qwen2.5-VL built offline (its accuracies mean nothing:
the weights are random; the run then measures the code path and its cost only). The output names the model.
Frames: --data (an .npz with images (N,H,W,3) uint8 and labels (N,) as class indices or letters; optional
episodes, split, agreement, classes), else Push-T episodes recorded with the scripted expert and labelled with the
oracle's phases (every --every-th step), else synthetic coloured frames. The split is by episode (last quarter of
the episodes held out). Writes bench/out/vlm.json and bench/out/vlm.md and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CLASSES = ["I", "N", "G", "S", "C", "E"]
OUT = Path(__file__).resolve().parent / "out"


def load_npz(path: Path) -> dict[str, Any]:
    data = np.load(path, allow_pickle=False)
    if "images" not in data or "labels" not in data:
        raise SystemExit(f"{path}: needs arrays 'images' and 'labels'")
    classes = [str(c) for c in data["classes"]] if "classes" in data else CLASSES
    labels = data["labels"]
    if labels.dtype.kind in "US":
        labels = np.array([classes.index(str(x)) for x in labels])
    n = len(labels)
    episodes = data["episodes"] if "episodes" in data else np.arange(n) // 10
    return {"images": data["images"], "labels": labels.astype(np.int64), "episodes": episodes,
            "split": data["split"].astype(str) if "split" in data else None,
            "agreement": data.get("agreement"), "classes": classes,
            "source": f"{path} ({n} frames)"}


def record_pusht(episodes: int, every: int, workdir: Path) -> dict[str, Any] | None:
    try:
        from policy.episodes import EpisodeStore
        from policy.record import record
    except ImportError:
        return None
    store_path = workdir / "pusht"
    record("pusht", episodes, store_path, seed=100000, image_size=96, progress=False)
    store = EpisodeStore.open(store_path)
    letters = store.phase_letters
    images, labels, eps = [], [], []
    phase = np.asarray(store.array("phase")[:])
    for e in range(store.n_episodes):
        sl = store.episode_slice(e)
        for t in range(0, sl.stop - sl.start, every):
            images.append(store.frame(e, t))
            labels.append(CLASSES.index(letters[int(phase[sl.start + t])]))
            eps.append(e)
    return {"images": np.stack(images), "labels": np.array(labels), "episodes": np.array(eps), "split": None,
            "agreement": None, "classes": CLASSES,
            "source": f"{episodes} Push-T episodes (scripted expert, seeds 100000..), every {every}th step, "
                      "oracle phases as labels"}


def synthetic(n: int = 60) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    colours = rng.integers(20, 235, (len(CLASSES), 3))
    labels = np.arange(n) % len(CLASSES)
    images = np.clip(colours[labels][:, None, None, :] + rng.normal(0, 20, (n, 96, 96, 3)), 0, 255)
    return {"images": images.astype(np.uint8), "labels": labels, "episodes": np.arange(n) // 6, "split": None,
            "agreement": None, "classes": CLASSES, "source": f"{n} synthetic coloured frames"}


def episode_split(episodes: np.ndarray) -> np.ndarray:
    uniq = list(dict.fromkeys(episodes.tolist()))
    held = set(uniq[len(uniq) - max(1, len(uniq) // 4):])
    return np.array(["test" if e in held else "train" for e in episodes.tolist()])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=os.environ.get("DASIP_VLM_PATH"))
    ap.add_argument("--data", type=Path)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--every", type=int, default=6)
    ap.add_argument("--shots", default="1,2,3")
    ap.add_argument("--lora-epochs", type=int, default=12)
    ap.add_argument("--lora-lr", type=float, default=2e-5)
    ap.add_argument("--lora-batch", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default=None)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    work = Path(tempfile.mkdtemp(prefix="dasip-bench-vlm-"))
    try:
        run(args, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def run(args: argparse.Namespace, work: Path) -> None:
    from classifiers.data import LabelledFrames
    from classifiers.vlm.fewshot import build_fewshot
    from classifiers.vlm.loading import load_vlm
    from classifiers.vlm.lora import train_lora
    from classifiers.vlm.tiny import build_tiny_qwen25vl

    if args.model:
        model_path, model_desc = args.model, f"{args.model}"
    else:
        model_path = build_tiny_qwen25vl(work / "tiny")
        model_desc = "tiny random Qwen2.5-VL built offline (random weights: accuracies are meaningless)"
    data = load_npz(args.data) if args.data else (record_pusht(args.episodes, args.every, work) or synthetic())
    split = data["split"] if data["split"] is not None else episode_split(np.asarray(data["episodes"]))
    classes = data["classes"]
    mapping = {c: "10:euler:ode:none" for c in classes}
    counts = {c: int((data["labels"] == i).sum()) for i, c in enumerate(classes)}
    print(f"model: {model_desc}\nframes: {data['source']}; labels {counts}; "
          f"train {int((split == 'train').sum())}, test {int((split == 'test').sum())}; torch threads {args.threads}")

    rows: list[dict[str, Any]] = []
    baseline: dict[str, Any] = {}
    vlm = load_vlm(model_path, device=args.device)
    frames = LabelledFrames(data["images"], data["labels"], split, classes, mapping, agreement=data["agreement"],
                            episodes=data["episodes"])
    for k in [int(s) for s in args.shots.split(",") if s]:
        t0 = time.perf_counter()
        out = build_fewshot(frames, work / f"fewshot{k}", shots=k, vlm=vlm)
        m = json.loads((out / "manifest.json").read_text())
        baseline = m["metrics"]["baseline"]
        rows.append({"classifier": f"few-shot, {k} img/cat", "accuracy": m["metrics"]["test"]["accuracy"],
                     "macro_f1": m["metrics"]["test"]["macro_f1"],
                     "median_ms": m["metrics"]["latency"]["median_ms"], "p95_ms": m["metrics"]["latency"]["p95_ms"],
                     "prompt_tokens": m["params"]["prompt_tokens"], "build_s": round(time.perf_counter() - t0, 2)})
        print(rows[-1])
    t0 = time.perf_counter()
    out = train_lora(frames, work / "lora", model_path=model_path, epochs=args.lora_epochs, lr=args.lora_lr,
                     batch_size=args.lora_batch, device=args.device)
    m = json.loads((out / "manifest.json").read_text())
    metrics = m["metrics"]
    rows.append({"classifier": f"LoRA fine-tuned ({m['params']['lora']['total_steps']} steps)",
                 "accuracy": metrics["test"]["accuracy"], "macro_f1": metrics["test"]["macro_f1"],
                 "median_ms": metrics["latency"]["median_ms"], "p95_ms": metrics["latency"]["p95_ms"],
                 "prompt_tokens": metrics["prompt_tokens"], "build_s": round(time.perf_counter() - t0, 2),
                 "train_s_per_step": metrics["timing"]["seconds_per_step"],
                 "train_accuracy": metrics.get("train_accuracy")})
    print(rows[-1])

    OUT.mkdir(exist_ok=True)
    result = {"model": model_desc, "frames": data["source"], "labels": counts, "device": vlm.device,
              "threads": args.threads, "rows": rows, "majority_baseline": baseline,
              "lora": {"epochs": args.lora_epochs, "lr": args.lora_lr, "batch_size": args.lora_batch}}
    (OUT / "vlm.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"Model: {model_desc}. Frames: {data['source']}. Device {vlm.device}, {args.threads} torch thread(s).",
             "", "| classifier | test accuracy | macro F1 | median ms/frame | p95 ms/frame | prompt tokens | "
             "build/train s |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['classifier']} | {r['accuracy']:.3f} | {r['macro_f1']:.3f} | {r['median_ms']:.1f} | "
                     f"{r['p95_ms']:.1f} | {r['prompt_tokens']} | {r['build_s']:.1f} |")
    if baseline:
        lines += ["", f"Majority-class baseline on the test split: {baseline['accuracy']:.3f} "
                      f"(always {baseline['label']})."]
    table = "\n".join(lines) + "\n"
    (OUT / "vlm.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
