"""Preprocessing shared by classifier training and inference.

One pipeline, described by a :class:`Preprocessing` stored in the artifact's manifest, so the runtime
sees a frame exactly as training did:

1. RGB uint8 (H, W, 3) -> resized to ``image_size`` x ``image_size`` (bilinear, antialiased; a
   non-square frame is squashed, not cropped, so nothing at the border is lost);
2. per-channel histogram equalisation (each image, each of R, G, B on its own: the paper's
   appendix), which removes global lighting and contrast differences;
3. scaled to [0, 1] and normalised with per-channel mean/std (computed on the training split).

Steps 1-2 give uint8 images (:func:`prepare`), step 3 gives the float tensor the network reads
(:meth:`Preprocessing.normalize`). Training augments between 2 and 3.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from torchvision.transforms.v2 import functional as TF


class ImageError(ValueError):
    """Images that are not RGB uint8 (H, W, 3): the message says which one and why."""


@dataclass
class Preprocessing:
    image_size: int = 32
    equalize: bool = True
    mean: list[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])
    std: list[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])
    resize: str = "bilinear-antialias"
    input: str = "RGB uint8 (H, W, 3)"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Preprocessing:
        try:
            size = int(data["image_size"])
            mean = [float(v) for v in data.get("mean", [0.5] * 3)]
            std = [float(v) for v in data.get("std", [0.5] * 3)]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"preprocessing: bad or missing field ({exc})") from None
        if size < 8 or len(mean) != 3 or len(std) != 3 or min(std) <= 0:
            raise ValueError("preprocessing: image_size must be >= 8 and mean/std three values (std > 0)")
        if data.get("resize", "bilinear-antialias") != "bilinear-antialias":
            raise ValueError(f"preprocessing: unknown resize {data.get('resize')!r}")
        return cls(image_size=size, equalize=bool(data.get("equalize", True)), mean=mean, std=std)

    def prepare(self, images: np.ndarray | Sequence[np.ndarray] | torch.Tensor) -> torch.Tensor:
        """Steps 1-2: images -> uint8 tensor (B, 3, S, S)."""
        return prepare(images, self.image_size, self.equalize)

    def normalize(self, batch: torch.Tensor) -> torch.Tensor:
        """Step 3: uint8 (B, 3, S, S) -> float32 normalised, on the batch's device."""
        # folded into one multiply-add: x * (1 / (255 std)) - mean / std
        scale = torch.tensor([1.0 / (255.0 * s) for s in self.std], dtype=torch.float32, device=batch.device)
        shift = torch.tensor([-m / s for m, s in zip(self.mean, self.std, strict=True)], dtype=torch.float32,
                             device=batch.device)
        return torch.addcmul(shift.view(1, 3, 1, 1), batch.to(torch.float32), scale.view(1, 3, 1, 1))

    def __call__(self, images: np.ndarray | Sequence[np.ndarray]) -> torch.Tensor:
        return self.normalize(self.prepare(images))


def _check_image(img: Any, where: str) -> np.ndarray:
    arr = np.asarray(img)
    if arr.dtype != np.uint8:
        raise ImageError(f"{where}: expected uint8 RGB, got dtype {arr.dtype}")
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ImageError(f"{where}: expected shape (H, W, 3), got {tuple(arr.shape)}")
    if arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ImageError(f"{where}: empty image {tuple(arr.shape)}")
    return arr


def _resize(chw: torch.Tensor, size: int) -> torch.Tensor:
    if chw.shape[-2:] == (size, size):
        return chw
    return TF.resize(chw, [size, size], interpolation=TF.InterpolationMode.BILINEAR, antialias=True)


def _own(a: np.ndarray) -> np.ndarray:
    # torch warns on read-only arrays (zarr reads, np.broadcast_to): copy those, reuse the rest
    return a if a.flags.writeable and a.flags.c_contiguous else np.array(a, order="C")


def prepare(
    images: np.ndarray | Sequence[np.ndarray] | torch.Tensor, size: int, equalize: bool = True
) -> torch.Tensor:
    """RGB uint8 images, (B, H, W, 3) array or a list of (H, W, 3) of any sizes -> uint8 (B, 3, size, size)."""
    if isinstance(images, torch.Tensor):
        images = images.cpu().numpy()
    if isinstance(images, np.ndarray):
        if images.dtype != np.uint8:
            raise ImageError(f"images: expected uint8 RGB, got dtype {images.dtype}")
        if images.ndim != 4 or images.shape[3] != 3:
            raise ImageError(f"images: expected shape (B, H, W, 3), got {tuple(images.shape)}")
        if images.shape[0] == 0:
            raise ImageError("images: empty batch")
        batch = _resize(torch.from_numpy(_own(images)).permute(0, 3, 1, 2), size)
    else:
        items = list(images)
        if not items:
            raise ImageError("images: empty batch")
        arrs = [_check_image(img, f"image {i}") for i, img in enumerate(items)]
        batch = torch.stack([_resize(torch.from_numpy(_own(a)).permute(2, 0, 1), size) for a in arrs])
    batch = batch.contiguous()
    return TF.equalize(batch) if equalize else batch


def channel_stats(prepared: torch.Tensor) -> tuple[list[float], list[float]]:
    """Per-channel mean and std of uint8 (B, 3, S, S) images scaled to [0, 1]."""
    x = prepared.to(torch.float64) / 255.0
    mean = x.mean(dim=(0, 2, 3))
    std = x.std(dim=(0, 2, 3), correction=0).clamp_min(1e-3)
    return [round(float(v), 6) for v in mean], [round(float(v), 6) for v in std]


def add_noise(
    images: np.ndarray | Sequence[np.ndarray], sigma: float, seed: int = 42
) -> np.ndarray | list[np.ndarray]:
    """Sensor noise as in the paper's robustness study: images scaled to [0, 1] plus N(0, sigma^2),
    clipped and returned as uint8 so they go through the usual preprocessing."""
    rng = np.random.default_rng(seed)

    def one(img: np.ndarray) -> np.ndarray:
        if sigma == 0:
            return img.copy()
        x = img.astype(np.float32) / 255.0
        x = np.clip(x + rng.normal(0.0, sigma, size=x.shape).astype(np.float32), 0.0, 1.0)
        return np.round(x * 255.0).astype(np.uint8)

    if isinstance(images, np.ndarray):
        return one(images)
    return [one(np.asarray(img)) for img in images]
