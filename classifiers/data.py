"""The data every classifier trainer takes: labelled frames with their split, classes and label -> triple mapping.

One type for the four entry points (``classifiers.training.train_classifier``, ``classifiers.vlm.fewshot.
build_fewshot``, ``classifiers.vlm.lora.train_lora`` and ``classifiers.vlm.distributed.launch_data_parallel``),
so that a snapshot's frames travel as one value instead of six positional arguments in a fixed order. It is a
plain container: each trainer checks what it needs and names the field in its own error type.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True, eq=False)
class LabelledFrames:
    """Frames and what the annotators said about them.

    images: RGB uint8 (N, H, W, 3) or a list of (H, W, 3) frames. targets: (N,) class indices into ``classes``
    or (N, C) vote distributions. split: (N,) of "train" / "val" / "test" per frame (episode-level, from the
    snapshot); None means every frame trains (the VLM trainers allow it). mapping: label -> triple string, kept
    in the artifact. agreement and episodes: per-frame vote agreement and episode name, used where exemplars
    are chosen (few-shot); None where unknown.
    """

    images: np.ndarray | Sequence[np.ndarray]
    targets: np.ndarray
    split: Sequence[str] | np.ndarray | None
    classes: Sequence[str]
    mapping: Mapping[str, str]
    agreement: Sequence[float] | None = None
    episodes: Sequence[Any] | None = None

    def __len__(self) -> int:
        return len(self.images)


__all__ = ["LabelledFrames"]
