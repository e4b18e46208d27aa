"""The paper's few-shot prompt: exemplar choice and one multi-image chat message with the query frame last.

A prompt is kept as a neutral list of parts (text, or the index of an image) so the same prompt renders as a
Hugging Face chat message (``{"type": "image"}`` parts, images passed to the processor in order) and as an
OpenAI-compatible message (``image_url`` parts with PNG data URLs).
"""

from __future__ import annotations

import base64
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from classifiers.vlm.errors import VLMError

# The paper's category mapping (appendix, "Few-shot VLM Classification").
PAPER_MEANINGS: dict[str, str] = {
    "I": "initialize",
    "N": "near",
    "G": "grab",
    "S": "stochastic exploration",
    "C": "continuous pushing",
    "E": "end state",
}
# The paper's prompt, verbatim.
PAPER_INSTRUCTION = (
    "simply pick the label from the sample images you see in prompt and tell me which one is closest to what you see"
)
# The fine-tuned classifier sees no sample images, so its instruction cannot mention them.
LORA_INSTRUCTION = "Tell me which label is closest to what you see"


@dataclass
class PromptSpec:
    """The text of a prompt: the classes in output order, what each means, and the instruction."""

    classes: list[str]
    meanings: dict[str, str] = field(default_factory=dict)
    instruction: str = PAPER_INSTRUCTION

    def __post_init__(self) -> None:
        if not self.classes:
            raise VLMError("prompt: no classes given")
        if len(set(self.classes)) != len(self.classes):
            raise VLMError(f"prompt: classes {self.classes} repeat a label")
        merged = {c: PAPER_MEANINGS.get(c.upper(), "") for c in self.classes}
        merged.update({k: v for k, v in self.meanings.items() if k in merged})
        unknown = [k for k in self.meanings if k not in merged]
        if unknown:
            raise VLMError(f"prompt: meanings given for labels {unknown} that are not among the classes {self.classes}")
        missing = [c for c, m in merged.items() if not m]
        if missing:
            raise VLMError(f"prompt: no meaning for labels {missing}; pass meanings={{label: text}}")
        self.meanings = merged

    def to_dict(self) -> dict[str, Any]:
        return {"classes": list(self.classes), "meanings": dict(self.meanings), "instruction": self.instruction}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PromptSpec:
        try:
            return cls(list(data["classes"]), dict(data.get("meanings", {})), str(data["instruction"]))
        except (KeyError, TypeError) as exc:
            raise VLMError(f"prompt.json: missing or bad field ({exc})") from None

    def legend(self) -> str:
        return ", ".join(f"{c} = {self.meanings[c]}" for c in self.classes)

    def answer_hint(self) -> str:
        return f"Answer with the label letter only ({', '.join(self.classes)})."


@dataclass
class Prompt:
    """Parts in order: ``("text", str)`` or ``("image", i)`` with ``images[i]`` an RGB uint8 array."""

    parts: list[tuple[str, Any]]
    images: list[np.ndarray]

    def hf_messages(self) -> list[dict[str, Any]]:
        content = [
            {"type": "text", "text": v} if kind == "text" else {"type": "image"} for kind, v in self.parts
        ]
        return [{"role": "user", "content": content}]

    def pil_images(self) -> list[Any]:
        """Images in the order they appear in the message (what the processor expects)."""
        from PIL import Image

        return [Image.fromarray(self.images[v]) for kind, v in self.parts if kind == "image"]

    def openai_messages(self) -> list[dict[str, Any]]:
        content: list[dict[str, Any]] = []
        for kind, v in self.parts:
            if kind == "text":
                content.append({"type": "text", "text": v})
            else:
                content.append({"type": "image_url", "image_url": {"url": png_data_url(self.images[v])}})
        return [{"role": "user", "content": content}]

    def text(self) -> str:
        """The prompt with images shown as <image>, for the artifact and for reading."""
        return "".join(v if kind == "text" else "<image>" for kind, v in self.parts)


def png_data_url(image: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def as_uint8_rgb(image: Any, where: str = "image") -> np.ndarray:
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise VLMError(f"{where}: expected an RGB uint8 array (H, W, 3), got {arr.dtype} {arr.shape}")
    return np.ascontiguousarray(arr)


def resize(image: np.ndarray, size: int) -> np.ndarray:
    """Square resize (bilinear) to size x size, as the paper's 224x224 inputs."""
    if image.shape[0] == size and image.shape[1] == size:
        return image
    from PIL import Image

    return np.asarray(Image.fromarray(image).resize((size, size), Image.BILINEAR))


def fewshot_prompt(spec: PromptSpec, exemplars: Mapping[str, Sequence[np.ndarray]], query: np.ndarray) -> Prompt:
    """The paper's multi-image prompt: labelled sample images per category, the instruction, the query last."""
    images: list[np.ndarray] = []
    parts: list[tuple[str, Any]] = [
        ("text", f"These are sample images of robot states with their labels. The labels are: {spec.legend()}.\n")
    ]
    for label in spec.classes:
        shots = list(exemplars.get(label, ()))
        if not shots:
            parts.append(("text", f"Label {label} ({spec.meanings[label]}): no sample image.\n"))
            continue
        parts.append(("text", f"Label {label} ({spec.meanings[label]}):"))
        for img in shots:
            parts.append(("image", len(images)))
            images.append(img)
        parts.append(("text", "\n"))
    parts.append(("text", f"Now {spec.instruction}. {spec.answer_hint()}\nImage to classify:"))
    parts.append(("image", len(images)))
    images.append(query)
    return Prompt(parts, images)


def single_image_prompt(spec: PromptSpec, query: np.ndarray) -> Prompt:
    """The fine-tuned classifier's prompt: the label legend, the instruction and the query image (no samples)."""
    text = f"The labels of robot states are: {spec.legend()}.\n{spec.instruction}. {spec.answer_hint()}\n"
    return Prompt([("text", text), ("image", 0)], [query])


def hard_labels(targets: np.ndarray, n_classes: int, where: str = "targets") -> tuple[np.ndarray, np.ndarray]:
    """(class index per frame, soft distribution per frame) from indices (N,) or distributions (N, C)."""
    t = np.asarray(targets)
    if t.ndim == 1:
        if t.size and (not np.issubdtype(t.dtype, np.integer) or t.min() < 0 or t.max() >= n_classes):
            raise VLMError(f"{where}: class indices must be integers in [0, {n_classes})")
        soft = np.zeros((len(t), n_classes), dtype=np.float32)
        soft[np.arange(len(t)), t.astype(np.int64)] = 1.0
        return t.astype(np.int64), soft
    if t.ndim == 2 and t.shape[1] == n_classes:
        soft = t.astype(np.float32)
        if (soft < 0).any():
            raise VLMError(f"{where}: soft labels must be non-negative")
        sums = soft.sum(1, keepdims=True)
        if (sums <= 0).any():
            raise VLMError(f"{where}: a soft label row sums to 0")
        soft = soft / sums
        return soft.argmax(1).astype(np.int64), soft
    raise VLMError(f"{where}: expected shape (N,) class indices or (N, {n_classes}) soft labels, got {t.shape}")


@dataclass
class Exemplar:
    """One chosen sample frame: where it came from and how sure the annotators were."""

    label: str
    index: int
    agreement: float
    episode: str


def select_exemplars(
    targets: np.ndarray,
    classes: Sequence[str],
    shots: int,
    agreement: Sequence[float] | np.ndarray | None = None,
    episodes: Sequence[Any] | None = None,
    eligible: np.ndarray | None = None,
) -> dict[str, list[Exemplar]]:
    """Up to ``shots`` frames per class: highest agreement first, each from a different episode where possible.

    Ties in agreement go to the earlier frame, so the choice is deterministic. When a class has frames from fewer
    episodes than ``shots``, the remaining places are filled with its next best frames from episodes already used.
    A class with no eligible frame gets no exemplar (the prompt says so).
    """
    if shots < 1:
        raise VLMError(f"shots must be at least 1, got {shots}")
    labels, soft = hard_labels(targets, len(classes))
    n = len(labels)
    agree = soft.max(1) if agreement is None else np.asarray(agreement, dtype=np.float64)
    if agree.shape != (n,):
        raise VLMError(f"agreement: expected {n} values, got shape {agree.shape}")
    eps = [str(i) for i in range(n)] if episodes is None else [str(e) for e in episodes]
    if len(eps) != n:
        raise VLMError(f"episodes: expected {n} values, got {len(eps)}")
    ok = np.ones(n, dtype=bool) if eligible is None else np.asarray(eligible, dtype=bool)
    chosen: dict[str, list[Exemplar]] = {}
    for ci, label in enumerate(classes):
        idx = [i for i in range(n) if ok[i] and labels[i] == ci]
        idx.sort(key=lambda i: (-agree[i], i))
        picked: list[int] = []
        seen: set[str] = set()
        for i in idx:
            if len(picked) == shots:
                break
            if eps[i] not in seen:
                picked.append(i)
                seen.add(eps[i])
        for i in idx:
            if len(picked) == shots:
                break
            if i not in picked:
                picked.append(i)
        chosen[label] = [Exemplar(label, i, float(agree[i]), eps[i]) for i in picked]
    return chosen
