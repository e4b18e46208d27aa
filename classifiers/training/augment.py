"""Training-time augmentation: batched flips, rotations and colour jitter, and sensor noise on the stored frames."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

from classifiers.params import TrainParams
from classifiers.preprocess import prepare
from classifiers.training.inputs import Images, take


def augmenter(params: TrainParams) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """Batched augmentation of uint8 (B, 3, S, S) frames with parameters drawn per image from torch's
    (seeded) RNG: horizontal flip (p = 0.5), rotation uniform in [-r, r] (bilinear, black fill) and colour
    jitter (brightness, contrast, saturation factors uniform in [1 - v, 1 + v], hue shift in [-h, h], applied
    in that order), the operations of torchvision's RandomHorizontalFlip, RandomRotation and ColorJitter.
    One batched pass instead of a per-image loop of torchvision transforms: a quarter of a CPU epoch saved."""
    b, c, s, h = params.color_jitter
    if not params.augment or not (params.flip or params.rotation > 0 or any(v > 0 for v in (b, c, s, h))):
        return None
    from torchvision.transforms.v2 import functional as TF

    def uniform(n: int, half_width: float, centre: float) -> torch.Tensor:
        return centre + (torch.rand(n) * 2 - 1) * half_width

    def apply(batch: torch.Tensor) -> torch.Tensor:
        n = batch.shape[0]
        x = batch.to(torch.float32) / 255.0
        if params.flip:
            flip = torch.rand(n) < 0.5
            x = torch.where(flip.view(n, 1, 1, 1), x.flip(-1), x)
        if params.rotation > 0:
            angle = torch.deg2rad(uniform(n, params.rotation, 0.0))
            cos, sin = torch.cos(angle), torch.sin(angle)
            theta = torch.stack([torch.stack([cos, -sin, torch.zeros(n)], 1),
                                 torch.stack([sin, cos, torch.zeros(n)], 1)], 1)
            grid = F.affine_grid(theta, list(x.shape), align_corners=False)
            x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        view = (n, 1, 1, 1)
        if b > 0:
            x = (x * uniform(n, b, 1.0).clamp_min(0).view(view)).clamp(0, 1)
        if c > 0:
            mean = TF.rgb_to_grayscale(x).mean(dim=(1, 2, 3), keepdim=True)
            x = (mean + (x - mean) * uniform(n, c, 1.0).clamp_min(0).view(view)).clamp(0, 1)
        if s > 0:
            grey = TF.rgb_to_grayscale(x)
            x = (grey + (x - grey) * uniform(n, s, 1.0).clamp_min(0).view(view)).clamp(0, 1)
        if h > 0:
            x = torch.stack([TF.adjust_hue(img, float(shift)) for img, shift in zip(x, uniform(n, h, 0.0),
                                                                                     strict=True)])
        return (x * 255.0).round().to(torch.uint8)

    return apply


def noisy_batches(images: Images, size: int, params: TrainParams) -> Callable[[np.ndarray], torch.Tensor]:
    """rows -> prepared uint8 training batch, half of it with sensor noise on the stored frames (torch's
    seeded RNG, so a resumed run draws what an uninterrupted one does)."""
    def noisy(img: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(np.asarray(img)).to(torch.float32) / 255.0
        single = x.ndim == 3  # one (H, W, 3) frame of a list of frames of different sizes
        x = x[None] if single else x
        n = x.shape[0]
        sigma = (torch.rand(n) * params.noise_augment * (torch.rand(n) < 0.5)).view(n, 1, 1, 1)
        x = (x + sigma * torch.randn(x.shape)).clamp_(0.0, 1.0)
        out = (x * 255.0).round_().to(torch.uint8).numpy()
        return out[0] if single else out

    def batch(rows: np.ndarray) -> torch.Tensor:
        picked = take(images, rows)
        out = noisy(picked) if isinstance(picked, np.ndarray) else [noisy(a) for a in picked]
        return prepare(out, size, params.equalize)

    return batch

