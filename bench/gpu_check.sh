#!/usr/bin/env bash
# GPU check of the VLM classifiers on the tiny offline Qwen2.5-VL (about 1-3 minutes on one GPU):
#   - LoRA training for 10 optimizer steps, unquantised (bf16), 8-bit and 4-bit NF4 (bitsandbytes), 224x224 images;
#     each trained adapter is loaded back through classifiers.artifact.load_artifact and must predict probabilities;
#   - few-shot prompting with 3 exemplars per category on CUDA.
# Prints seconds per optimizer step, latency per frame and peak GPU memory for each, as a table.
# Fails loudly (non-zero exit, one line saying why) without CUDA or without bitsandbytes.
#
#   bench/gpu_check.sh            # PYTHON=/path/to/python to use another interpreter than .venv/bin/python
#
# Needs: the project's venv plus bitsandbytes (pip install 'dasip-studio[gpu]'). Nothing is downloaded.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TOKENIZERS_PARALLELISM=false OMP_NUM_THREADS=${OMP_NUM_THREADS:-4}

exec timeout 300 "$PY" - <<'EOF'
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

if not torch.cuda.is_available():
    sys.exit("gpu_check: FAILED: CUDA is not available (torch.cuda.is_available() is False); this check needs a GPU")
try:
    import bitsandbytes
except ImportError:
    sys.exit("gpu_check: FAILED: bitsandbytes is not installed; pip install 'dasip-studio[gpu]'")

from classifiers.artifact import load_artifact
from classifiers.data import LabelledFrames
from classifiers.vlm.fewshot import build_fewshot
from classifiers.vlm.loading import load_vlm
from classifiers.vlm.lora import train_lora
from classifiers.vlm.tiny import build_tiny_qwen25vl

print(f"device: {torch.cuda.get_device_name(0)}; torch {torch.__version__}; bitsandbytes {bitsandbytes.__version__}")
classes = list("INGSCE")
mapping = {c: "10:euler:ode:none" for c in classes}
rng = np.random.default_rng(0)
colours = rng.integers(20, 235, (6, 3))
labels = np.arange(24) % 6
images = np.clip(colours[labels][:, None, None, :] + rng.normal(0, 20, (24, 96, 96, 3)), 0, 255).astype(np.uint8)
split = ["train"] * 18 + ["test"] * 6
data = LabelledFrames(images, labels, split, classes, mapping)

work = Path(tempfile.mkdtemp(prefix="dasip-gpu-check-"))
# A 224x224 pixel budget (64 tokens per image), as the paper trains; the tiny default is 56x56.
model = build_tiny_qwen25vl(work / "tiny", pixels=224 * 224)
rows = []
failures = []
for quant in ("none", "8bit", "nf4"):
    torch.cuda.empty_cache()
    torch.cuda.reset_peak_memory_stats()
    try:
        out = train_lora(data, work / f"lora-{quant}", model_path=model,
                         quantization=quant, max_steps=10, micro_batch_size=4, batch_size=8, lr=1e-3,
                         image_size=224, device="cuda", evaluate_train=False)
        manifest = json.loads((out / "manifest.json").read_text())
        used = manifest["params"]["lora"]["quantization_used"]
        if used != quant:
            raise RuntimeError(f"asked for {quant}, trained with {used}")
        timing = manifest["metrics"]["timing"]
        clf = load_artifact(out, quantization=quant, device="cuda")
        probs = clf.predict(images[:4])
        if probs.shape != (4, 6) or not np.allclose(probs.sum(1), 1.0, atol=1e-4):
            raise RuntimeError(f"predict gave {probs.shape} / sums {probs.sum(1)}")
        rows.append((f"LoRA {quant}", timing["seconds_per_step"], manifest["metrics"]["latency"]["median_ms"],
                     torch.cuda.max_memory_allocated() / 2**20))
    except Exception as exc:  # report every path, then fail
        failures.append(f"LoRA {quant}: {type(exc).__name__}: {exc}")

torch.cuda.empty_cache()
torch.cuda.reset_peak_memory_stats()
try:
    vlm = load_vlm(model, device="cuda")
    t0 = time.perf_counter()
    out = build_fewshot(data, work / "fewshot", shots=3, vlm=vlm)
    manifest = json.loads((out / "manifest.json").read_text())
    rows.append(("few-shot 3 img/cat", None, manifest["metrics"]["latency"]["median_ms"],
                 torch.cuda.max_memory_allocated() / 2**20))
except Exception as exc:
    failures.append(f"few-shot: {type(exc).__name__}: {exc}")

print("\n| path | s / optimizer step (batch 8) | median ms / frame | peak GPU MiB |")
print("|---|---|---|---|")
for name, step, lat, mem in rows:
    print(f"| {name} | {'-' if step is None else f'{step:.3f}'} | {lat:.1f} | {mem:.0f} |")
if failures:
    print("\ngpu_check: FAILED:\n  " + "\n  ".join(failures), file=sys.stderr)
    sys.exit(1)
print("\ngpu_check: OK")
EOF
