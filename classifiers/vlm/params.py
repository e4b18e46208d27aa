"""Training parameters of the LoRA fine-tuned VLM (classifiers.vlm.lora), defaults the paper's, and their bounds.

One pydantic model, `LoraParams`: `train_lora` takes it (in a LoraRun, or its fields as keyword overrides), the
app's lora-vlm job params extend it (its fields are the job's fields and draw the new-job form) and the artifact's
manifest stores it. No torch here: a web process checks a job's parameters with it.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from classifiers.config import Params
from classifiers.vlm.errors import VLMError

# The paper trains on 224x224 images; this caps the processor's pixel budget (Qwen2.5-VL-7B's default allows
# up to 1280 tokens per image).
DEFAULT_IMAGE_SIZE = 224
Precision = Literal["auto", "fp32", "fp16", "bf16"]
Quantization = Literal["none", "8bit", "nf4"]
# transformers.get_scheduler's schedules that need no arguments beyond the warm-up and the step count
Scheduler = Literal["linear", "cosine", "cosine_with_restarts", "polynomial", "constant", "constant_with_warmup",
                    "inverse_sqrt"]
LANGUAGE_TARGETS: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


class LoraParams(Params):
    """Every training parameter, defaults the paper's. Stored in the artifact's manifest."""

    error = VLMError

    rank: int = Field(16, ge=1, le=1024, description="LoRA rank of the language layers")
    alpha: int = Field(32, ge=1, le=4096, description="LoRA alpha of the language layers")
    dropout: float = Field(0.05, ge=0.0, lt=1.0)
    vision_rank: int = Field(8, ge=1, le=1024, description="LoRA rank of the vision layers")
    vision_alpha: int = Field(16, ge=1, le=4096)
    target_modules: list[str] = Field(list(LANGUAGE_TARGETS), min_length=1, max_length=64,
                                      description="module names the adapters go on")
    lr: float = Field(2e-5, gt=0.0, le=1.0, description="AdamW's learning rate")
    weight_decay: float = Field(0.01, ge=0.0, le=1.0)
    warmup_ratio: float = Field(0.03, ge=0.0, lt=1.0, description="share of the steps spent warming up")
    lr_scheduler: Scheduler = "linear"
    epochs: int = Field(12, ge=1, le=1000)
    batch_size: int = Field(32, ge=1, le=4096, description="effective: micro_batch_size x accumulation x processes")
    micro_batch_size: int = Field(4, ge=1, le=512)
    max_seq_length: int = Field(200, ge=1, le=100000, description="tokens a prompt may take")
    image_size: int = Field(DEFAULT_IMAGE_SIZE, ge=28, le=1024)
    gradient_checkpointing: bool = True
    precision: Precision = Field("auto", description="fp32 on CPU; bf16 (fp16 where bf16 is missing) on GPU")
    quantization: Quantization = Field("none", description="bitsandbytes, only on a CUDA worker")
    max_grad_norm: float = Field(1.0, gt=0.0)
    max_steps: int | None = Field(None, ge=1, le=10**7, description="stop after this many optimizer steps")
    seed: int = Field(0, ge=0, le=2**31 - 1)
