"""LoRA fine-tuning of Qwen2.5-VL as a difficulty classifier (the paper's fine-tuned VLM), and its artifact.

The defaults are the paper's (appendix, "Fine-tuned VLM Implementation"): language layers rank 16 / alpha 32,
vision layers rank 8 / alpha 16, dropout 0.05 on q/k/v/o/gate/up/down projections; AdamW lr 2e-5, weight decay
0.01, 3% warm-up, 12 epochs, batch 32 (by gradient accumulation), 224x224 images, at most 200 tokens, gradient
checkpointing, half precision and optional 8-bit / NF4 quantization on GPU.

Each frame is one chat turn: the label legend, the instruction and the frame; the answer is one token, the label
letter, and the loss is the cross-entropy of that token only (soft targets: the vote distribution). Prediction
reads the label tokens' logits at the same position (constrained scoring).

Training runs through ``accelerate``: one process, or data-parallel under ``torchrun`` / ``accelerate launch``
(see ``classifiers.vlm.distributed``). Hooks: ``progress(fraction, message)``, ``should_stop()`` (raises
Cancelled, nothing is written at ``out``) and ``checkpoint_dir`` (saved every ``checkpoint_every`` optimizer
steps; a rerun with the same arguments resumes from the last one).

Artifact kind ``lora-vlm`` (registered on import)::

    ARTIFACT/
      manifest.json     params.model = {path, config_hash, model_type}; params.lora/training; metrics
      adapter/          peft adapter (adapter_config.json, adapter_model.safetensors)
      prompt.json       classes, meanings, instruction, rendered prompt
      merged/           optional: base + adapter merged, a plain Hugging Face model folder
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from classifiers.artifact import Manifest, read_manifest, register_kind, write_artifact
from classifiers.atomic import atomic_path
from classifiers.vlm.errors import Cancelled, VLMError
from classifiers.vlm.evaluation import (
    evaluate_frames,
    held_out_mask,
    majority_baseline,
    score_probs,
    write_confusion,
)
from classifiers.vlm.fewshot import check_model_hash, resolve_artifact_model
from classifiers.vlm.loading import (
    DEFAULT_IMAGE_SIZE,
    LoadedVLM,
    check_model_source,
    label_token_ids,
    load_processor,
    load_vlm,
    pixel_budget,
    resolve_device,
    resolve_quantization,
)
from classifiers.vlm.prompt import (
    LORA_INSTRUCTION,
    Prompt,
    PromptSpec,
    as_uint8_rgb,
    hard_labels,
    resize,
    single_image_prompt,
)
from classifiers.vlm.scoring import LabelScorer, encode

KIND = "lora-vlm"
LANGUAGE_TARGETS: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
# Module names under the vision tower (Qwen2.5-VL: model.visual.blocks.N.mlp.{gate,up,down}_proj match the
# target names; its fused attention "qkv"/"proj" do not).
VISION_PATTERN = r"visual\..*"

log = logging.getLogger(__name__)
Progress = Callable[[float, str], None]


@dataclass
class LoraParams:
    """Every training parameter, defaults the paper's. Stored in the artifact's manifest."""

    rank: int = 16
    alpha: int = 32
    dropout: float = 0.05
    vision_rank: int = 8
    vision_alpha: int = 16
    target_modules: list[str] = field(default_factory=lambda: list(LANGUAGE_TARGETS))
    lr: float = 2e-5
    weight_decay: float = 0.01
    warmup_ratio: float = 0.03
    lr_scheduler: str = "linear"
    epochs: int = 12
    batch_size: int = 32  # effective: micro_batch_size x accumulation x processes
    micro_batch_size: int = 4
    max_seq_length: int = 200
    image_size: int = DEFAULT_IMAGE_SIZE
    gradient_checkpointing: bool = True
    precision: str = "auto"  # fp32 on CPU; bf16 (fp16 where bf16 is missing) on GPU
    quantization: str = "none"  # "8bit" or "nf4": CUDA only
    max_grad_norm: float = 1.0
    max_steps: int | None = None  # stop early after this many optimizer steps (tests, quick runs)
    seed: int = 0

    def check(self) -> None:
        positive = ("rank", "alpha", "vision_rank", "vision_alpha", "epochs", "batch_size", "micro_batch_size",
                    "max_seq_length", "image_size")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise VLMError(f"LoRA parameter {name} must be at least 1, got {getattr(self, name)}")
        if not 0 <= self.dropout < 1:
            raise VLMError(f"LoRA parameter dropout must be in [0, 1), got {self.dropout}")
        if self.lr <= 0 or self.weight_decay < 0 or not 0 <= self.warmup_ratio < 1:
            raise VLMError("LoRA parameters: lr must be > 0, weight_decay >= 0, warmup_ratio in [0, 1)")
        if self.max_steps is not None and self.max_steps < 1:
            raise VLMError(f"LoRA parameter max_steps must be at least 1, got {self.max_steps}")
        if not self.target_modules:
            raise VLMError("LoRA parameter target_modules is empty")


def _checkpointing(model: Any, on: bool, kwargs: dict[str, Any] | None = None) -> None:
    """Activation (gradient) checkpointing on or off: transformers 5 renamed gradient_checkpointing_* to
    activation_checkpointing_* (the old names warn and go in v6); older releases only have the old ones."""
    prefix = "activation" if hasattr(model, "activation_checkpointing_enable") else "gradient"
    if on:
        getattr(model, f"{prefix}_checkpointing_enable")(**{f"{prefix}_checkpointing_kwargs": kwargs})
    elif hasattr(model, f"{prefix}_checkpointing_disable"):
        getattr(model, f"{prefix}_checkpointing_disable")()


def lora_config(p: LoraParams):
    from peft import LoraConfig

    return LoraConfig(
        r=p.rank,
        lora_alpha=p.alpha,
        lora_dropout=p.dropout,
        target_modules=list(p.target_modules),
        rank_pattern={VISION_PATTERN: p.vision_rank},
        alpha_pattern={VISION_PATTERN: p.vision_alpha},
        bias="none",
    )


def applied_ranks(peft_model: Any) -> dict[str, tuple[int, float]]:
    """Module name -> (rank, alpha) of every LoRA layer, read from the layers themselves."""
    from peft.tuners.lora import LoraLayer

    out: dict[str, tuple[int, float]] = {}
    for name, module in peft_model.named_modules():
        if isinstance(module, LoraLayer) and "default" in module.r:
            out[name] = (int(module.r["default"]), float(module.lora_alpha["default"]))
    return out


def rank_summary(peft_model: Any) -> dict[str, Any]:
    ranks = applied_ranks(peft_model)
    vision = {r for n, r in ranks.items() if ".visual." in f".{n}"}
    language = {r for n, r in ranks.items() if ".visual." not in f".{n}"}
    return {
        "layers": len(ranks),
        "vision_layers": sum(1 for n in ranks if ".visual." in f".{n}"),
        "vision": sorted(vision),
        "language": sorted(language),
    }


class LoraClassifier:
    """``classes`` and ``predict(images) -> (B, C)``: one single-image prompt per frame on the adapted model."""

    def __init__(self, spec: PromptSpec, vlm: LoadedVLM, image_size: int = DEFAULT_IMAGE_SIZE,
                 batch_size: int = 8) -> None:
        self.spec = spec
        self.classes = list(spec.classes)
        self.vlm = vlm
        self.image_size = image_size
        self.scorer = LabelScorer(vlm, self.classes, batch_size=batch_size)

    def prompt(self, image: np.ndarray) -> Prompt:
        return single_image_prompt(self.spec, resize(as_uint8_rgb(image, "query image"), self.image_size))

    def logits(self, images: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        return self.scorer.logits([self.prompt(im) for im in images])

    def predict(self, images: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        return self.scorer.probs([self.prompt(im) for im in images])


# ----------------------------------------------------------------------------------------------- training


def _fingerprint(p: LoraParams, ref_hash: str, images: Sequence[np.ndarray], soft: np.ndarray, world: int,
                 spec: PromptSpec) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"params": asdict(p), "model": ref_hash, "world": world, "prompt": spec.to_dict()},
                        sort_keys=True).encode())
    for im in images:
        h.update(im.tobytes())
    h.update(np.ascontiguousarray(soft).tobytes())
    return h.hexdigest()


def _save_checkpoint(ckpt: Path, peft_model: Any, optimizer: Any, scheduler: Any, state: dict[str, Any]) -> None:
    """Atomically replace ckpt/last: adapter weights, optimizer, scheduler and the loop position."""
    import torch
    from peft import get_peft_model_state_dict
    from safetensors.torch import save_file

    with atomic_path(ckpt / "last", folder=True) as tmp:
        weights = {k: v.detach().cpu().contiguous() for k, v in get_peft_model_state_dict(peft_model).items()}
        save_file(weights, str(tmp / "adapter.safetensors"))
        torch.save({"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict()}, tmp / "optim.pt")
        (tmp / "state.json").write_text(json.dumps(state, indent=2) + "\n")


def _load_checkpoint(ckpt: Path, fingerprint: str) -> dict[str, Any] | None:
    last = ckpt / "last"
    if not (last / "state.json").is_file():
        return None
    try:
        state = json.loads((last / "state.json").read_text())
    except (OSError, ValueError) as exc:
        raise VLMError(f"{last}: checkpoint state.json unreadable ({exc})") from None
    if state.get("fingerprint") != fingerprint:
        raise VLMError(
            f"{last}: this checkpoint belongs to a different run (other data, model or parameters); "
            "use another checkpoint_dir or delete it"
        )
    return state


def _restore(ckpt: Path, peft_model: Any, optimizer: Any, scheduler: Any) -> None:
    import torch
    from peft import set_peft_model_state_dict
    from safetensors.torch import load_file

    last = ckpt / "last"
    set_peft_model_state_dict(peft_model, load_file(str(last / "adapter.safetensors")))
    blob = torch.load(last / "optim.pt", map_location="cpu", weights_only=False)
    optimizer.load_state_dict(blob["optimizer"])
    scheduler.load_state_dict(blob["scheduler"])


def _make_accelerator(precision: str, device: str):
    from accelerate import Accelerator

    mixed = "no"
    if device.startswith("cuda"):
        import torch

        if precision == "fp16" or (precision == "auto" and not torch.cuda.is_bf16_supported()):
            mixed = "fp16"
        elif precision in ("bf16", "auto"):
            mixed = "bf16"
    try:
        return Accelerator(cpu=not device.startswith("cuda"), mixed_precision=mixed)
    except ValueError as exc:  # accelerate keeps one state per process
        raise VLMError(f"cannot train with precision {precision!r} in this process ({exc}); use a fresh worker") from None


def train_lora(
    images: Sequence[np.ndarray] | np.ndarray,
    targets: np.ndarray,
    split: Sequence[str] | None,
    classes: Sequence[str],
    mapping: Mapping[str, str],
    out: str | os.PathLike[str],
    *,
    model_path: str | os.PathLike[str] | None = None,
    snapshot: Mapping[str, Any] | None = None,
    meanings: Mapping[str, str] | None = None,
    instruction: str = LORA_INSTRUCTION,
    params: LoraParams | None = None,
    device: str | None = None,
    progress: Progress | None = None,
    should_stop: Callable[[], bool] | None = None,
    checkpoint_dir: str | os.PathLike[str] | None = None,
    checkpoint_every: int = 50,
    export_merged: bool = False,
    evaluate_train: bool = True,
    rank_state_dir: str | os.PathLike[str] | None = None,
    **overrides: Any,
) -> Path:
    """Fine-tune a LoRA adapter on the frames of the "train" split and write a ``lora-vlm`` artifact at ``out``.

    ``targets``: class indices (N,) or vote distributions (N, C). ``split``: "train"/"val"/"test" per frame (None:
    all frames train); the held-out split ("test", else "val") is evaluated at the end. Training parameters are
    ``params`` or keyword overrides of :class:`LoraParams` (e.g. ``epochs=3, lr=1e-4``). Under torchrun every
    process calls this; rank 0 writes the artifact (and ``rank_state_dir``, if given, gets every rank's final
    adapter weights, for checking that the ranks agree).
    """
    import torch
    from peft import get_peft_model, get_peft_model_state_dict
    from transformers import get_scheduler

    p = params or LoraParams()
    if overrides:
        unknown = sorted(set(overrides) - set(asdict(p)))
        if unknown:
            raise VLMError(f"train_lora: unknown parameters {unknown}")
        p = LoraParams(**{**asdict(p), **overrides})
    p.check()
    classes = list(classes)
    missing = [c for c in classes if c not in mapping]
    if missing:
        raise VLMError(f"mapping: no triple for labels {missing}")
    if len(images) != len(targets):
        raise VLMError(f"images: {len(images)} images but {len(targets)} targets")
    imgs = [resize(as_uint8_rgb(im, f"images[{i}]"), p.image_size) for i, im in enumerate(images)]
    hard, soft = hard_labels(np.asarray(targets), len(classes))
    train_mask = np.ones(len(imgs), bool) if split is None else np.asarray(split).astype(str) == "train"
    held_mask, held_name = held_out_mask(split, len(imgs))
    train_idx = np.flatnonzero(train_mask)
    if train_idx.size == 0:
        raise VLMError("split: no frame is in the 'train' split")
    spec = PromptSpec(classes, dict(meanings or {}), instruction)
    say = progress or (lambda f, m: None)

    dev = resolve_device(device)
    accelerator = _make_accelerator(p.precision, dev)
    main = accelerator.is_main_process
    world, rank = accelerator.num_processes, accelerator.process_index
    quant = resolve_quantization(p.quantization, dev)
    notes: list[str] = []
    if p.quantization not in ("none", None) and quant == "none":
        notes.append(f"CUDA is not available: training unquantised on {dev} (asked for {p.quantization})")
        if main:
            say(0.0, notes[-1])
    ref = check_model_source(model_path)
    fingerprint = _fingerprint(p, ref.config_hash, [imgs[i] for i in train_idx], soft[train_idx], world, spec)
    ckpt = Path(checkpoint_dir) if checkpoint_dir is not None else None
    resume = _load_checkpoint(ckpt, fingerprint) if ckpt is not None else None

    if main:
        say(0.0, "loading the base model")
    # A fresh instance for training: a 4-bit model that already ran inference fails to train (FACTS).
    vlm = load_vlm(ref.path, device=str(accelerator.device), precision=p.precision, quantization=quant,
                   image_size=p.image_size,
                   device_map={"": accelerator.local_process_index} if quant != "none" else None)
    model = vlm.model
    model.config.use_cache = False
    label_ids = label_token_ids(vlm.processor.tokenizer, classes)
    gc_kwargs = {"use_reentrant": False}
    if quant != "none":
        from peft import prepare_model_for_kbit_training

        model = prepare_model_for_kbit_training(model, use_gradient_checkpointing=p.gradient_checkpointing,
                                                activation_checkpointing_kwargs=gc_kwargs)
    elif p.gradient_checkpointing:
        _checkpointing(model, True, gc_kwargs)
    torch.manual_seed(p.seed)
    peft_model = get_peft_model(model, lora_config(p))
    ranks = rank_summary(peft_model)
    vlm.model = peft_model

    prompts = [single_image_prompt(spec, im) for im in imgs]
    # Fail before training when a prompt is too long (every frame has the same size, so the same length).
    encode(vlm.processor, prompts[:1], "cpu", max_length=p.max_seq_length)
    prompt_tokens = int(encode(vlm.processor, prompts[:1], "cpu")["attention_mask"].sum())
    metrics: dict[str, Any] = {"notes": notes} if notes else {}
    clf = LoraClassifier(spec, vlm, p.image_size, batch_size=max(p.micro_batch_size, 1))
    # Not on a quantized model: inference before training breaks training of a 4-bit instance (FACTS).
    if evaluate_train and main and resume is None and quant == "none":
        metrics["train_accuracy_before"] = _accuracy(clf, [imgs[i] for i in train_idx], hard[train_idx], classes)

    # Steps: every process sees ceil(n / world) frames an epoch, in micro-batches; accumulate to the batch size.
    per_rank = math.ceil(train_idx.size / world)
    micro_per_epoch = math.ceil(per_rank / p.micro_batch_size)
    accum = max(1, math.ceil(p.batch_size / (p.micro_batch_size * world)))
    steps_per_epoch = math.ceil(micro_per_epoch / accum)
    total = p.epochs * steps_per_epoch
    if p.max_steps is not None:
        total = min(total, p.max_steps)
    warmup = math.ceil(p.warmup_ratio * total)
    trainable = [t for t in peft_model.parameters() if t.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=p.lr, weight_decay=p.weight_decay)
    scheduler = get_scheduler(p.lr_scheduler, optimizer, num_warmup_steps=warmup, num_training_steps=total)
    if resume is not None:
        _restore(ckpt, peft_model, optimizer, scheduler)
    # The scheduler is stepped by hand: accelerate's wrapper would step it once per process.
    ddp_model, optimizer = accelerator.prepare(peft_model, optimizer)
    soft_t = torch.from_numpy(soft)
    label_ids_t = torch.tensor(label_ids)

    step = int(resume["step"]) if resume else 0
    history: list[dict[str, Any]] = list(resume.get("history", [])) if resume else []
    if main and resume:
        say(step / total, f"resumed from the checkpoint at step {step}/{total}")
    step_times: list[float] = []
    if torch.cuda.is_available() and dev.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    ddp_model.train()

    def check_stop() -> None:
        # Every process checks the flag together, so all of them stop at the same micro-batch.
        if should_stop is not None and should_stop():
            accelerator.set_trigger()
        if accelerator.check_trigger():
            raise Cancelled("LoRA training cancelled")

    try:
        for epoch in range(p.epochs):
            if step >= total:
                break
            gen = np.random.default_rng([p.seed, epoch])
            order = train_idx[gen.permutation(train_idx.size)]
            order = np.concatenate([order, order[: per_rank * world - order.size]])  # equal shares per process
            mine = order[rank::world]
            micro = [mine[i : i + p.micro_batch_size] for i in range(0, mine.size, p.micro_batch_size)]
            groups = [micro[i : i + accum] for i in range(0, len(micro), accum)]
            for g, group in enumerate(groups):
                global_step = epoch * steps_per_epoch + g
                if global_step < step:
                    continue  # done before the checkpoint we resumed from
                if step >= total:
                    break
                t0 = time.perf_counter()
                # Dropout noise depends only on (seed, rank, step), so a resumed run repeats the same updates.
                torch.manual_seed(p.seed * 1_000_003 + rank * 7919 + step)
                loss_sum, correct, seen = 0.0, 0, 0
                for j, mb in enumerate(group):
                    check_stop()
                    enc = encode(vlm.processor, [prompts[i] for i in mb], str(accelerator.device),
                                 max_length=p.max_seq_length)
                    sync = accelerator.no_sync(ddp_model) if j < len(group) - 1 else contextlib.nullcontext()
                    with sync:
                        logits = ddp_model(**enc, logits_to_keep=1, use_cache=False).logits[:, -1, :].float()
                        logp = torch.log_softmax(logits, dim=-1)[:, label_ids_t.to(logits.device)]
                        target = soft_t[mb].to(logits.device)
                        loss = -(target * logp).sum(1).mean()
                        accelerator.backward(loss / len(group))
                    loss_sum += float(loss.detach()) * len(mb)
                    correct += int((logp.argmax(1).cpu() == torch.from_numpy(hard[mb])).sum())
                    seen += len(mb)
                if p.max_grad_norm > 0:
                    accelerator.clip_grad_norm_(trainable, p.max_grad_norm)
                optimizer.step()
                if not accelerator.optimizer_step_was_skipped:
                    scheduler.step()
                optimizer.zero_grad(set_to_none=True)
                step += 1
                stats = torch.tensor([loss_sum, correct, seen], dtype=torch.float64, device=accelerator.device)
                stats = accelerator.reduce(stats, reduction="sum")
                loss_mean = float(stats[0] / stats[2])
                history.append({"step": step, "epoch": epoch + 1, "loss": loss_mean,
                                "accuracy": float(stats[1] / stats[2]), "lr": float(scheduler.get_last_lr()[0])})
                step_times.append(time.perf_counter() - t0)
                if main:
                    say(step / total, f"epoch {epoch + 1}/{p.epochs} step {step}/{total} loss {loss_mean:.4f}")
                if ckpt is not None and (step % max(1, checkpoint_every) == 0 or step == total):
                    if main:
                        _save_checkpoint(ckpt, accelerator.unwrap_model(ddp_model), optimizer, scheduler,
                                         {"fingerprint": fingerprint, "step": step, "total": total,
                                          "history": history})
                    accelerator.wait_for_everyone()
        check_stop()
    except Cancelled:
        if main:
            say(step / max(total, 1), f"cancelled at step {step}/{total}")
        raise

    peft_model = accelerator.unwrap_model(ddp_model)
    peft_model.eval()
    if p.gradient_checkpointing:
        with contextlib.suppress(Exception):
            _checkpointing(peft_model, False)
    peft_model.config.use_cache = True
    vlm.model = peft_model
    if rank_state_dir is not None:
        from safetensors.torch import save_file

        Path(rank_state_dir).mkdir(parents=True, exist_ok=True)
        weights = {k: v.detach().cpu().contiguous() for k, v in get_peft_model_state_dict(peft_model).items()}
        save_file(weights, str(Path(rank_state_dir) / f"rank{rank}.safetensors"))
    accelerator.wait_for_everyone()
    if not main:
        accelerator.wait_for_everyone()
        return Path(out)

    timing: dict[str, Any] = {
        "seconds_per_step": float(np.mean(step_times[1:] or step_times)) if step_times else None,
        "steps": step,
    }
    if torch.cuda.is_available() and dev.startswith("cuda"):
        timing["peak_gpu_memory_mb"] = torch.cuda.max_memory_allocated() / 2**20
    metrics.update({"history": history, "timing": timing, "ranks": ranks, "prompt_tokens": prompt_tokens})
    if history:
        metrics["train_loss_first"] = history[0]["loss"]
        metrics["train_loss_last"] = history[-1]["loss"]
    if evaluate_train:
        metrics["train_accuracy"] = _accuracy(clf, [imgs[i] for i in train_idx], hard[train_idx], classes)
    metrics["held_out_split"] = held_name
    if held_mask.any():
        say(1.0, f"evaluating the {held_name} split")
        scores, _, latency = evaluate_frames(clf, [imgs[i] for i in np.flatnonzero(held_mask)], hard[held_mask],
                                             classes, should_stop=should_stop)
        metrics[held_name] = scores
        metrics["latency"] = latency
        metrics["baseline"] = majority_baseline(hard[train_idx], hard[held_mask], classes)
    lo, hi = pixel_budget(vlm.processor.image_processor)
    manifest = Manifest(
        kind=KIND,
        classes=classes,
        mapping={c: mapping[c] for c in classes},
        preprocessing={"image_size": p.image_size, "resize": "bilinear square", "min_pixels": lo, "max_pixels": hi},
        metrics=metrics,
        snapshot=dict(snapshot or {}),
        params={
            "model": ref.to_dict(),
            "lora": {**asdict(p), "quantization_used": quant, "processes": world,
                     "effective_batch_size": p.micro_batch_size * accum * world, "accumulation": accum,
                     "total_steps": total, "warmup_steps": warmup},
            "merged": bool(export_merged),
        },
    )
    with write_artifact(out, manifest) as tmp:
        peft_model.save_pretrained(tmp / "adapter")
        blank = np.zeros((p.image_size, p.image_size, 3), np.uint8)
        (tmp / "prompt.json").write_text(
            json.dumps({**spec.to_dict(), "rendered": clf.prompt(blank).text()}, indent=2) + "\n")
        if held_name in metrics:
            write_confusion(tmp, metrics[held_name], classes,
                            f"LoRA VLM, {held_name} split: accuracy {metrics[held_name]['accuracy']:.3f}")
        if export_merged:
            say(1.0, "merging the adapter into the base model")
            _write_merged(ref.path, tmp / "adapter", tmp / "merged", p.image_size)
    if ckpt is not None:  # the run is complete: its resume state is no longer needed
        shutil.rmtree(ckpt / "last", ignore_errors=True)
    accelerator.wait_for_everyone()
    say(1.0, f"wrote {out}")
    return Path(out)


def _accuracy(clf: LoraClassifier, images: Sequence[np.ndarray], hard: np.ndarray, classes: Sequence[str]) -> float:
    was_training = clf.vlm.model.training
    try:
        probs = clf.predict(images)
    finally:
        clf.vlm.model.train(was_training)
    return float(score_probs(probs, hard, classes)["accuracy"])


# ------------------------------------------------------------------------------------- merge and loading


def _write_merged(base_path: str, adapter_dir: Path, dest: Path, image_size: int) -> None:
    """Base (unquantised, its own dtype) + adapter merged, saved with the processor as a plain HF folder."""
    from peft import PeftModel
    from transformers import AutoModelForImageTextToText

    base = AutoModelForImageTextToText.from_pretrained(base_path, dtype="auto")
    merged = PeftModel.from_pretrained(base, str(adapter_dir)).merge_and_unload()
    merged.save_pretrained(dest)
    load_processor(base_path, image_size=image_size).save_pretrained(dest)


def export_merged(artifact: str | os.PathLike[str], out: str | os.PathLike[str],
                  model_path: str | os.PathLike[str] | None = None) -> Path:
    """Write the base model with the artifact's adapter merged in to ``out`` (atomically), a plain HF folder."""
    folder = Path(artifact)
    manifest = read_manifest(folder)
    if manifest.kind != KIND:
        raise VLMError(f"{folder}: not a {KIND} artifact (kind {manifest.kind!r})")
    ref = check_model_source(resolve_artifact_model(folder, manifest, model_path))
    check_model_hash(folder, manifest, ref)
    out = Path(out)
    if out.exists():
        raise VLMError(f"{out}: already exists")
    image_size = int(manifest.preprocessing.get("image_size", DEFAULT_IMAGE_SIZE))
    with atomic_path(out) as tmp:  # save_pretrained makes the folder
        _write_merged(ref.path, folder / "adapter", tmp, image_size)
    return out


def load_lora(
    folder: Path,
    manifest: Manifest,
    *,
    model_path: str | os.PathLike[str] | None = None,
    vlm: LoadedVLM | None = None,
    device: str | None = None,
    precision: str = "auto",
    quantization: str | None = None,
    merge: bool = False,
    use_merged: bool = False,
    batch_size: int = 8,
    check_hash: bool = True,
) -> LoraClassifier:
    """Loader of kind ``lora-vlm``: base model + adapter (``merge=True`` merges in memory), or ``merged/``."""
    from peft import PeftModel

    folder = Path(folder)
    try:
        spec = PromptSpec.from_dict(json.loads((folder / "prompt.json").read_text()))
    except (OSError, ValueError) as exc:
        raise VLMError(f"{folder}: prompt.json unreadable ({exc})") from None
    image_size = int(manifest.preprocessing.get("image_size", DEFAULT_IMAGE_SIZE))
    if use_merged:
        if not (folder / "merged").is_dir():
            raise VLMError(f"{folder}: no merged/ model in this artifact (train with export_merged=True)")
        vlm = load_vlm(folder / "merged", device=device, precision=precision, quantization=quantization,
                       image_size=image_size)
        return LoraClassifier(spec, vlm, image_size, batch_size)
    if not (folder / "adapter" / "adapter_config.json").is_file():
        raise VLMError(f"{folder}: no adapter/adapter_config.json")
    if vlm is None:
        vlm = load_vlm(resolve_artifact_model(folder, manifest, model_path), device=device, precision=precision,
                       quantization=quantization, image_size=image_size)
    if check_hash:
        check_model_hash(folder, manifest, vlm.ref)
    model = PeftModel.from_pretrained(vlm.model, str(folder / "adapter"))
    if merge:
        model = model.merge_and_unload()
    model.eval()
    vlm.model = model
    return LoraClassifier(spec, vlm, image_size, batch_size)


register_kind(KIND, load_lora)
