"""Per-dimension min/max normalisation to [-1, 1] (Diffusion Policy's "limits" normaliser).

Stored as `normalizer.json` in a checkpoint: {"state": {"min": [...], "max": [...]}, "action": {...}}.
A dimension that never changes in the data (max - min below `eps`) maps to 0 and back to its constant, so
a constant column never divides by ~0.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

NORMALIZER_NAME = "normalizer.json"


class NormalizerError(ValueError):
    """A normaliser file or statistics that cannot be used."""


class MinMax:
    """Affine map of each dimension from [min, max] to [-1, 1]."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, eps: float = 1e-6) -> None:
        lo = np.asarray(lo, dtype=np.float64).reshape(-1)
        hi = np.asarray(hi, dtype=np.float64).reshape(-1)
        if lo.shape != hi.shape:
            raise NormalizerError(f"min has {lo.size} values but max has {hi.size}")
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise NormalizerError("min/max contain NaN or infinity")
        if (hi < lo).any():
            raise NormalizerError(f"max < min in dimension(s) {np.nonzero(hi < lo)[0].tolist()}")
        self.lo, self.hi = lo, hi
        span = hi - lo
        constant = span < eps
        # x_n = scale * x + offset; constant dims get scale 0 (-> 0) and invert to their centre.
        self.scale = np.where(constant, 0.0, 2.0 / np.where(constant, 1.0, span))
        self.offset = np.where(constant, 0.0, -1.0 - lo * self.scale)
        self.inv_scale = np.where(constant, 0.0, span / 2.0)
        self.inv_offset = np.where(constant, (lo + hi) / 2.0, lo + span / 2.0)

    @property
    def dim(self) -> int:
        return int(self.lo.size)

    @classmethod
    def fit(cls, data: np.ndarray) -> MinMax:
        data = np.asarray(data, dtype=np.float64)
        if data.ndim != 2 or data.shape[0] == 0:
            raise NormalizerError(f"fit needs a non-empty (N, D) array, got shape {data.shape}")
        return cls(data.min(axis=0), data.max(axis=0))

    def _params(self, like: torch.Tensor | np.ndarray, inverse: bool):
        a, b = (self.inv_scale, self.inv_offset) if inverse else (self.scale, self.offset)
        if isinstance(like, torch.Tensor):
            return (torch.as_tensor(a, dtype=like.dtype, device=like.device),
                    torch.as_tensor(b, dtype=like.dtype, device=like.device))
        dtype = like.dtype if np.issubdtype(like.dtype, np.floating) else np.float32
        return a.astype(dtype), b.astype(dtype)

    def _check(self, x: torch.Tensor | np.ndarray) -> None:
        if x.shape[-1] != self.dim:
            raise NormalizerError(f"expected last dimension {self.dim}, got shape {tuple(x.shape)}")

    def normalize(self, x):
        self._check(x)
        a, b = self._params(x, inverse=False)
        return x * a + b

    def unnormalize(self, x):
        self._check(x)
        a, b = self._params(x, inverse=True)
        return x * a + b

    def to_dict(self) -> dict[str, list[float]]:
        return {"min": self.lo.tolist(), "max": self.hi.tolist()}


class Normalizer:
    """One MinMax per array name (e.g. "state", "action")."""

    def __init__(self, stats: Mapping[str, MinMax]) -> None:
        self.stats = dict(stats)

    def __getitem__(self, key: str) -> MinMax:
        try:
            return self.stats[key]
        except KeyError:
            raise NormalizerError(f"normaliser has no statistics for {key!r} (has {sorted(self.stats)})") from None

    def __contains__(self, key: str) -> bool:
        return key in self.stats

    @classmethod
    def fit(cls, arrays: Mapping[str, np.ndarray]) -> Normalizer:
        return cls({k: MinMax.fit(v) for k, v in arrays.items()})

    def to_dict(self) -> dict[str, dict[str, list[float]]]:
        return {k: v.to_dict() for k, v in self.stats.items()}

    @classmethod
    def from_dict(cls, data: object, source: str = "normalizer") -> Normalizer:
        if not isinstance(data, dict) or not data:
            raise NormalizerError(f"{source}: expected an object of name -> {{min, max}}")
        stats = {}
        for key, entry in data.items():
            if not isinstance(entry, dict) or "min" not in entry or "max" not in entry:
                raise NormalizerError(f"{source}: entry {key!r} needs 'min' and 'max' lists")
            try:
                stats[key] = MinMax(np.asarray(entry["min"], dtype=np.float64),
                                    np.asarray(entry["max"], dtype=np.float64))
            except (TypeError, ValueError) as exc:
                raise NormalizerError(f"{source}: entry {key!r}: {exc}") from None
        return cls(stats)

    def save(self, directory: str | Path) -> Path:
        path = Path(directory) / NORMALIZER_NAME
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, directory: str | Path) -> Normalizer:
        path = Path(directory) / NORMALIZER_NAME
        if not path.is_file():
            raise NormalizerError(f"{path}: missing")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise NormalizerError(f"{path}: not valid JSON ({exc.msg})") from None
        return cls.from_dict(data, source=str(path))
