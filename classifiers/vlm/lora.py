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
import dataclasses
import hashlib
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from classifiers.artifact import Manifest, read_manifest, register_kind, write_artifact
from classifiers.atomic import atomic_path
from classifiers.data import LabelledFrames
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
    LoadedVLM,
    check_model_source,
    label_token_ids,
    load_processor,
    load_vlm,
    pixel_budget,
    resolve_device,
    resolve_quantization,
)
from classifiers.vlm.params import DEFAULT_IMAGE_SIZE, LoraParams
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
# Module names under the vision tower (Qwen2.5-VL: model.visual.blocks.N.mlp.{gate,up,down}_proj match the
# target names; its fused attention "qkv"/"proj" do not).
VISION_PATTERN = r"visual\..*"

log = logging.getLogger(__name__)
Progress = Callable[[float, str], None]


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


@dataclass
class LoraRun:
    """One LoRA training run's settings besides its data and hooks: the base model, the prompt, the training
    parameters and what to write. ``train_lora``'s keyword overrides set these fields or those of ``params``."""

    model_path: str | os.PathLike[str] | None = None  # a local model folder (None: DASIP_VLM_PATH)
    snapshot: Mapping[str, Any] | None = None  # recorded in the manifest
    meanings: Mapping[str, str] | None = None  # prompt words of custom labels
    instruction: str = LORA_INSTRUCTION
    params: LoraParams = field(default_factory=LoraParams)
    device: str | None = None  # None: cuda when available
    checkpoint_every: int = 50  # optimizer steps between resume states (with a checkpoint_dir)
    export_merged: bool = False  # also write merged/: base + adapter as a plain Hugging Face folder
    evaluate_train: bool = True  # training-split accuracy before and after training
    rank_state_dir: str | os.PathLike[str] | None = None  # every rank's final adapter weights (DDP checks)

    @classmethod
    def build(cls, run: LoraRun | None, overrides: Mapping[str, Any]) -> LoraRun:
        """``run`` (or the defaults) with keyword overrides of its fields and of its params' fields, checked."""
        base = run or cls()
        run_names = {f.name for f in dataclasses.fields(cls)}
        param_names = set(LoraParams.model_fields)
        unknown = sorted(set(overrides) - run_names - param_names)
        if unknown:
            raise VLMError(f"train_lora: unknown parameters {unknown}")
        p = overrides.get("params", base.params) or LoraParams()
        given = {k: v for k, v in overrides.items() if k in param_names and k not in run_names}
        p = LoraParams.from_mapping(p, **given)
        fields = {k: v for k, v in overrides.items() if k in run_names and k != "params"}
        return dataclasses.replace(base, **fields, params=p)


def _fingerprint(p: LoraParams, ref_hash: str, images: Sequence[np.ndarray], soft: np.ndarray, world: int,
                 spec: PromptSpec) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"params": p.model_dump(), "model": ref_hash, "world": world, "prompt": spec.to_dict()},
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



@dataclass
class _Schedule:
    """Optimizer steps: every process sees ceil(n / world) frames an epoch, in micro-batches, and accumulates
    gradients up to the batch size."""

    per_rank: int
    accum: int
    steps_per_epoch: int
    total: int
    warmup: int

    @classmethod
    def plan(cls, p: LoraParams, n_train: int, world: int) -> _Schedule:
        per_rank = math.ceil(n_train / world)
        micro_per_epoch = math.ceil(per_rank / p.micro_batch_size)
        accum = max(1, math.ceil(p.batch_size / (p.micro_batch_size * world)))
        steps_per_epoch = math.ceil(micro_per_epoch / accum)
        total = p.epochs * steps_per_epoch
        if p.max_steps is not None:
            total = min(total, p.max_steps)
        return cls(per_rank, accum, steps_per_epoch, total, math.ceil(p.warmup_ratio * total))


class _LoraTraining:
    """One call of ``train_lora`` (one process, or one torchrun rank) as named steps over shared state: check
    the data, start the process group, load the model, plan the steps, fit epoch by epoch (checkpointing), finish
    the model, evaluate and publish the artifact."""

    def __init__(self, data: LabelledFrames, out: str | os.PathLike[str], run: LoraRun, progress: Progress | None,
                 should_stop: Callable[[], bool] | None, checkpoint_dir: str | os.PathLike[str] | None) -> None:
        self.run, self.p, self.out = run, run.params, out
        self.say: Progress = progress or (lambda f, m: None)
        self.should_stop = should_stop
        self.ckpt = Path(checkpoint_dir) if checkpoint_dir is not None else None
        self.history: list[dict[str, Any]] = []
        self.step_times: list[float] = []
        self.step = 0
        self._check_data(data)

    def _check_data(self, data: LabelledFrames) -> None:
        """Frames resized to the training size, (hard, soft) targets, the training rows and the held-out split."""
        self.classes = list(data.classes)
        missing = [c for c in self.classes if c not in data.mapping]
        if missing:
            raise VLMError(f"mapping: no triple for labels {missing}")
        self.mapping = data.mapping
        if len(data.images) != len(data.targets):
            raise VLMError(f"images: {len(data.images)} images but {len(data.targets)} targets")
        size = self.p.image_size
        self.imgs = [resize(as_uint8_rgb(im, f"images[{i}]"), size) for i, im in enumerate(data.images)]
        self.hard, self.soft = hard_labels(np.asarray(data.targets), len(self.classes))
        split = data.split
        train_mask = np.ones(len(self.imgs), bool) if split is None else np.asarray(split).astype(str) == "train"
        self.held_mask, self.held_name = held_out_mask(split, len(self.imgs))
        self.train_idx = np.flatnonzero(train_mask)
        if self.train_idx.size == 0:
            raise VLMError("split: no frame is in the 'train' split")
        self.spec = PromptSpec(self.classes, dict(self.run.meanings or {}), self.run.instruction)

    def _train_frames(self) -> list[np.ndarray]:
        return [self.imgs[i] for i in self.train_idx]

    def start(self) -> None:
        """The accelerator (process group), the quantization this device allows, the base model's reference and
        the resume state of this run, if any."""
        p = self.p
        self.dev = resolve_device(self.run.device)
        self.accelerator = _make_accelerator(p.precision, self.dev)
        self.main = self.accelerator.is_main_process
        self.world, self.rank = self.accelerator.num_processes, self.accelerator.process_index
        self.quant = resolve_quantization(p.quantization, self.dev)
        self.notes: list[str] = []
        if p.quantization not in ("none", None) and self.quant == "none":
            self.notes.append(f"CUDA is not available: training unquantised on {self.dev} "
                              f"(asked for {p.quantization})")
            if self.main:
                self.say(0.0, self.notes[-1])
        self.ref = check_model_source(self.run.model_path)
        self.fingerprint = _fingerprint(p, self.ref.config_hash, self._train_frames(), self.soft[self.train_idx],
                                        self.world, self.spec)
        self.resume = _load_checkpoint(self.ckpt, self.fingerprint) if self.ckpt is not None else None

    def load(self) -> None:
        """A fresh base model with the LoRA adapter, the prompts (checked against max_seq_length) and the
        classifier that evaluates it."""
        import torch
        from peft import get_peft_model

        p, quant = self.p, self.quant
        if self.main:
            self.say(0.0, "loading the base model")
        # A fresh instance for training: a 4-bit model that already ran inference fails to train (FACTS).
        vlm = load_vlm(self.ref.path, device=str(self.accelerator.device), precision=p.precision,
                       quantization=quant, image_size=p.image_size,
                       device_map={"": self.accelerator.local_process_index} if quant != "none" else None)
        model = vlm.model
        model.config.use_cache = False
        self.label_ids = label_token_ids(vlm.processor.tokenizer, self.classes)
        gc_kwargs = {"use_reentrant": False}
        if quant != "none":
            from peft import prepare_model_for_kbit_training

            model = prepare_model_for_kbit_training(model, use_gradient_checkpointing=p.gradient_checkpointing,
                                                    activation_checkpointing_kwargs=gc_kwargs)
        elif p.gradient_checkpointing:
            _checkpointing(model, True, gc_kwargs)
        torch.manual_seed(p.seed)
        self.peft_model = get_peft_model(model, lora_config(p))
        self.ranks = rank_summary(self.peft_model)
        vlm.model = self.peft_model
        self.vlm = vlm
        self.prompts = [single_image_prompt(self.spec, im) for im in self.imgs]
        # Fail before training when a prompt is too long (every frame has the same size, so the same length).
        encode(vlm.processor, self.prompts[:1], "cpu", max_length=p.max_seq_length)
        self.prompt_tokens = int(encode(vlm.processor, self.prompts[:1], "cpu")["attention_mask"].sum())
        self.metrics: dict[str, Any] = {"notes": self.notes} if self.notes else {}
        self.clf = LoraClassifier(self.spec, vlm, p.image_size, batch_size=max(p.micro_batch_size, 1))
        # Not on a quantized model: inference before training breaks training of a 4-bit instance (FACTS).
        if self.run.evaluate_train and self.main and self.resume is None and quant == "none":
            self.metrics["train_accuracy_before"] = _accuracy(self.clf, self._train_frames(),
                                                              self.hard[self.train_idx], self.classes)

    def plan(self) -> None:
        """The step schedule, optimizer and learning-rate scheduler (restored on resume), wrapped for DDP."""
        import torch
        from transformers import get_scheduler

        p = self.p
        self.schedule = s = _Schedule.plan(p, self.train_idx.size, self.world)
        self.trainable = [t for t in self.peft_model.parameters() if t.requires_grad]
        optimizer = torch.optim.AdamW(self.trainable, lr=p.lr, weight_decay=p.weight_decay)
        self.scheduler = get_scheduler(p.lr_scheduler, optimizer, num_warmup_steps=s.warmup,
                                       num_training_steps=s.total)
        if self.resume is not None:
            _restore(self.ckpt, self.peft_model, optimizer, self.scheduler)
        # The scheduler is stepped by hand: accelerate's wrapper would step it once per process.
        self.ddp_model, self.optimizer = self.accelerator.prepare(self.peft_model, optimizer)
        self.soft_t = torch.from_numpy(self.soft)
        self.label_ids_t = torch.tensor(self.label_ids)
        if self.resume:
            self.step = int(self.resume["step"])
            self.history = list(self.resume.get("history", []))
            if self.main:
                self.say(self.step / s.total, f"resumed from the checkpoint at step {self.step}/{s.total}")
        if torch.cuda.is_available() and self.dev.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        self.ddp_model.train()

    def check_stop(self) -> None:
        # Every process checks the flag together, so all of them stop at the same micro-batch.
        if self.should_stop is not None and self.should_stop():
            self.accelerator.set_trigger()
        if self.accelerator.check_trigger():
            raise Cancelled("LoRA training cancelled")

    def fit(self) -> None:
        """Every epoch until the planned steps are done; a cancel says where it stopped."""
        total = self.schedule.total
        try:
            for epoch in range(self.p.epochs):
                if self.step >= total:
                    break
                self.fit_epoch(epoch)
            self.check_stop()
        except Cancelled:
            if self.main:
                self.say(self.step / max(total, 1), f"cancelled at step {self.step}/{total}")
            raise

    def fit_epoch(self, epoch: int) -> None:
        """This process's share of one seeded shuffle, in groups of micro-batches (one optimizer step each);
        steps done before the resumed checkpoint are skipped."""
        p, s = self.p, self.schedule
        gen = np.random.default_rng([p.seed, epoch])
        order = self.train_idx[gen.permutation(self.train_idx.size)]
        order = np.concatenate([order, order[: s.per_rank * self.world - order.size]])  # equal shares per process
        mine = order[self.rank::self.world]
        micro = [mine[i : i + p.micro_batch_size] for i in range(0, mine.size, p.micro_batch_size)]
        groups = [micro[i : i + s.accum] for i in range(0, len(micro), s.accum)]
        for g, group in enumerate(groups):
            if epoch * s.steps_per_epoch + g < self.step:
                continue  # done before the checkpoint we resumed from
            if self.step >= s.total:
                break
            self.optimizer_step(group, epoch)
            self.checkpoint()

    def optimizer_step(self, group: list[np.ndarray], epoch: int) -> None:
        """Accumulate the group's micro-batches, step, and log the loss and accuracy summed over processes."""
        import torch

        t0 = time.perf_counter()
        p, accelerator = self.p, self.accelerator
        # Dropout noise depends only on (seed, rank, step), so a resumed run repeats the same updates.
        torch.manual_seed(p.seed * 1_000_003 + self.rank * 7919 + self.step)
        sums = [0.0, 0, 0]  # loss x frames, correct, frames
        for j, mb in enumerate(group):
            self.check_stop()
            loss, correct = self._micro_batch(mb, len(group), last=j == len(group) - 1)
            sums = [sums[0] + loss * len(mb), sums[1] + correct, sums[2] + len(mb)]
        if p.max_grad_norm > 0:
            accelerator.clip_grad_norm_(self.trainable, p.max_grad_norm)
        self.optimizer.step()
        if not accelerator.optimizer_step_was_skipped:
            self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.step += 1
        stats = torch.tensor(sums, dtype=torch.float64, device=accelerator.device)
        stats = accelerator.reduce(stats, reduction="sum")
        loss_mean = float(stats[0] / stats[2])
        accuracy, lr = float(stats[1] / stats[2]), float(self.scheduler.get_last_lr()[0])
        self.history.append({"step": self.step, "epoch": epoch + 1, "loss": loss_mean, "accuracy": accuracy, "lr": lr})
        self.step_times.append(time.perf_counter() - t0)
        if self.main:
            self.say(self.step / self.schedule.total,
                     f"epoch {epoch + 1}/{p.epochs} step {self.step}/{self.schedule.total} loss {loss_mean:.4f}")

    def _micro_batch(self, mb: np.ndarray, n_micro: int, last: bool) -> tuple[float, int]:
        """Forward and backward of one micro-batch (gradients synchronised on the group's last) -> (its mean
        loss, its correct answers)."""
        import torch

        accelerator = self.accelerator
        enc = encode(self.vlm.processor, [self.prompts[i] for i in mb], str(accelerator.device),
                     max_length=self.p.max_seq_length)
        sync = contextlib.nullcontext() if last else accelerator.no_sync(self.ddp_model)
        with sync:
            logits = self.ddp_model(**enc, logits_to_keep=1, use_cache=False).logits[:, -1, :].float()
            logp = torch.log_softmax(logits, dim=-1)[:, self.label_ids_t.to(logits.device)]
            target = self.soft_t[mb].to(logits.device)
            loss = -(target * logp).sum(1).mean()
            accelerator.backward(loss / n_micro)
        return float(loss.detach()), int((logp.argmax(1).cpu() == torch.from_numpy(self.hard[mb])).sum())

    def checkpoint(self) -> None:
        """Every checkpoint_every steps and at the end: rank 0 replaces the resume state, the others wait."""
        s = self.schedule
        if self.ckpt is None or not (self.step % max(1, self.run.checkpoint_every) == 0 or self.step == s.total):
            return
        if self.main:
            _save_checkpoint(self.ckpt, self.accelerator.unwrap_model(self.ddp_model), self.optimizer,
                             self.scheduler, {"fingerprint": self.fingerprint, "step": self.step, "total": s.total,
                                              "history": self.history})
        self.accelerator.wait_for_everyone()

    def finish(self) -> None:
        """The trained adapter back in inference mode (and every rank's weights saved when asked)."""
        from peft import get_peft_model_state_dict

        peft_model = self.accelerator.unwrap_model(self.ddp_model)
        peft_model.eval()
        if self.p.gradient_checkpointing:
            with contextlib.suppress(Exception):
                _checkpointing(peft_model, False)
        peft_model.config.use_cache = True
        self.vlm.model = self.peft_model = peft_model
        if self.run.rank_state_dir is not None:
            from safetensors.torch import save_file

            folder = Path(self.run.rank_state_dir)
            folder.mkdir(parents=True, exist_ok=True)
            weights = {k: v.detach().cpu().contiguous() for k, v in get_peft_model_state_dict(peft_model).items()}
            save_file(weights, str(folder / f"rank{self.rank}.safetensors"))
        self.accelerator.wait_for_everyone()

    def evaluate(self) -> dict[str, Any]:
        """The metrics: loss history, timing, applied ranks, training accuracy and the held-out split's scores."""
        import torch

        metrics, history, times = self.metrics, self.history, self.step_times
        timing: dict[str, Any] = {
            "seconds_per_step": float(np.mean(times[1:] or times)) if times else None,
            "steps": self.step,
        }
        if torch.cuda.is_available() and self.dev.startswith("cuda"):
            timing["peak_gpu_memory_mb"] = torch.cuda.max_memory_allocated() / 2**20
        metrics.update({"history": history, "timing": timing, "ranks": self.ranks,
                        "prompt_tokens": self.prompt_tokens})
        if history:
            metrics["train_loss_first"] = history[0]["loss"]
            metrics["train_loss_last"] = history[-1]["loss"]
        if self.run.evaluate_train:
            metrics["train_accuracy"] = _accuracy(self.clf, self._train_frames(), self.hard[self.train_idx],
                                                  self.classes)
        held, name = self.held_mask, self.held_name
        metrics["held_out_split"] = name
        if held.any():
            self.say(1.0, f"evaluating the {name} split")
            scores, _, latency = evaluate_frames(self.clf, [self.imgs[i] for i in np.flatnonzero(held)],
                                                 self.hard[held], self.classes, should_stop=self.should_stop)
            metrics[name] = scores
            metrics["latency"] = latency
            metrics["baseline"] = majority_baseline(self.hard[self.train_idx], self.hard[held], self.classes)
        return metrics

    def manifest(self, metrics: dict[str, Any]) -> Manifest:
        p, s = self.p, self.schedule
        lo, hi = pixel_budget(self.vlm.processor.image_processor)
        return Manifest(
            kind=KIND,
            classes=self.classes,
            mapping={c: self.mapping[c] for c in self.classes},
            preprocessing={"image_size": p.image_size, "resize": "bilinear square", "min_pixels": lo,
                           "max_pixels": hi},
            metrics=metrics,
            snapshot=dict(self.run.snapshot or {}),
            params={
                "model": self.ref.to_dict(),
                "lora": {**p.to_dict(), "quantization_used": self.quant, "processes": self.world,
                         "effective_batch_size": p.micro_batch_size * s.accum * self.world,
                         "accumulation": s.accum, "total_steps": s.total, "warmup_steps": s.warmup},
                "merged": bool(self.run.export_merged),
            },
        )

    def publish(self, metrics: dict[str, Any]) -> None:
        """The artifact at ``out`` (atomically); the finished run's resume state is dropped."""
        p, name = self.p, self.held_name
        with write_artifact(self.out, self.manifest(metrics)) as tmp:
            self.peft_model.save_pretrained(tmp / "adapter")
            blank = np.zeros((p.image_size, p.image_size, 3), np.uint8)
            (tmp / "prompt.json").write_text(
                json.dumps({**self.spec.to_dict(), "rendered": self.clf.prompt(blank).text()}, indent=2) + "\n")
            if name in metrics:
                write_confusion(tmp, metrics[name], self.classes,
                                f"LoRA VLM, {name} split: accuracy {metrics[name]['accuracy']:.3f}")
            if self.run.export_merged:
                self.say(1.0, "merging the adapter into the base model")
                _write_merged(self.ref.path, tmp / "adapter", tmp / "merged", p.image_size)
        if self.ckpt is not None:  # the run is complete: its resume state is no longer needed
            shutil.rmtree(self.ckpt / "last", ignore_errors=True)
        self.accelerator.wait_for_everyone()
        self.say(1.0, f"wrote {self.out}")


def train_lora(
    data: LabelledFrames,
    out: str | os.PathLike[str],
    run: LoraRun | None = None,
    *,
    progress: Progress | None = None,
    should_stop: Callable[[], bool] | None = None,
    checkpoint_dir: str | os.PathLike[str] | None = None,
    **overrides: Any,
) -> Path:
    """Fine-tune a LoRA adapter on the frames of the "train" split and write a ``lora-vlm`` artifact at ``out``.

    ``data.targets``: class indices (N,) or vote distributions (N, C); ``data.split``: "train"/"val"/"test" per
    frame (None: all frames train); the held-out split ("test", else "val") is evaluated at the end. ``run``
    (a :class:`LoraRun`) and keyword ``overrides`` of its fields or of :class:`LoraParams` (e.g. ``model_path=...,
    epochs=3, lr=1e-4``) set the run. ``checkpoint_dir``: resume state, saved every ``checkpoint_every`` optimizer
    steps. Under torchrun every process calls this; rank 0 writes the artifact.
    """
    training = _LoraTraining(data, out, LoraRun.build(run, overrides), progress, should_stop, checkpoint_dir)
    training.start()
    training.load()
    training.plan()
    training.fit()
    training.finish()
    if not training.main:
        training.accelerator.wait_for_everyone()
        return Path(out)
    training.publish(training.evaluate())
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
