"""Constrained scoring: the model's logits of the label tokens at the answer position.

The answer position is the first token after the chat template's generation prompt (``<|im_start|>assistant\\n``).
A softmax over the label tokens only turns those logits into a probability over the project's labels, so the
classifier never produces unparseable text.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from classifiers.vlm.errors import VLMError
from classifiers.vlm.loading import LoadedVLM, label_token_ids
from classifiers.vlm.prompt import Prompt


def encode(processor: Any, prompts: Sequence[Prompt], device: str, max_length: int | None = None) -> dict:
    """Tokenise prompts (left-padded) with their images in message order."""
    texts = [
        processor.apply_chat_template(p.hf_messages(), tokenize=False, add_generation_prompt=True) for p in prompts
    ]
    images = [img for p in prompts for img in p.pil_images()]
    enc = processor(text=texts, images=images or None, padding=True, return_tensors="pt")
    if max_length is not None:
        lengths = enc["attention_mask"].sum(1)
        longest = int(lengths.max())
        if longest > max_length:
            raise VLMError(
                f"prompt is {longest} tokens, more than max_seq_length={max_length}: "
                "shorten the label meanings or the instruction, or lower image_size"
            )
    return {k: v.to(device) if hasattr(v, "to") else v for k, v in enc.items()}


def answer_logits(model: Any, enc: dict, label_ids: Sequence[int]) -> Any:
    """(B, C) logits of the label tokens at the answer position (the last column: prompts are left-padded)."""
    out = model(**enc, logits_to_keep=1, use_cache=False)
    last = out.logits[:, -1, :].float()
    return last, last[:, list(label_ids)]


class LabelScorer:
    """Scores prompts on a loaded model: ``probs(prompts) -> (B, C)`` over ``classes``."""

    def __init__(self, vlm: LoadedVLM, classes: Sequence[str], batch_size: int = 1) -> None:
        self.vlm = vlm
        self.classes = list(classes)
        self.label_ids = label_token_ids(vlm.processor.tokenizer, self.classes)
        self.batch_size = max(1, int(batch_size))

    def logits(self, prompts: Sequence[Prompt]) -> np.ndarray:
        import torch

        rows: list[np.ndarray] = []
        self.vlm.model.eval()
        with torch.inference_mode():
            for start in range(0, len(prompts), self.batch_size):
                enc = encode(self.vlm.processor, prompts[start : start + self.batch_size], self.vlm.device)
                _, lab = answer_logits(self.vlm.model, enc, self.label_ids)
                rows.append(lab.cpu().numpy())
        return np.concatenate(rows, 0) if rows else np.zeros((0, len(self.classes)), np.float32)

    def probs(self, prompts: Sequence[Prompt]) -> np.ndarray:
        return softmax(self.logits(prompts))


def softmax(logits: np.ndarray) -> np.ndarray:
    z = logits.astype(np.float64) - logits.max(axis=1, keepdims=True)
    e = np.exp(z)
    return (e / e.sum(axis=1, keepdims=True)).astype(np.float32)
