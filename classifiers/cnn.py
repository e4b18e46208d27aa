"""The paper's lightweight CNN, a ResNet-18 variant, and the loader of their artifacts.

Importing this module registers the artifact kinds ``cnn`` and ``resnet18`` with
:mod:`classifiers.artifact`, so ``load_artifact(path)`` returns a :class:`CNNClassifier`; ``load_committee(path)``
returns the networks of an artifact trained with a committee (``TrainParams.committee``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from classifiers.artifact import (
    ArtifactError,
    Manifest,
    committee_files,
    read_manifest,
    register_kind,
    sha256_file,
)
from classifiers.preprocess import Preprocessing

KINDS = ("cnn", "resnet18")
WEIGHTS = "model.safetensors"
# ResNet-18's stem and four stages divide the side by 32: at 96 px the last stage still sees a 3x3
# map (Push-T frames are 96 px, robomimic's 84 px are upscaled a little); 32 px would leave 1x1.
DEFAULT_IMAGE_SIZE = {"cnn": 32, "resnet18": 96}


class PaperCNN(nn.Module):
    """Appendix table "Lightweight CNN architecture": three conv3x3 (32, 64, 128) + BatchNorm + ReLU +
    2x2 max-pool blocks, flatten (2048 at 32 px), FC 256 + ReLU + dropout 0.5, FC n_classes.
    Outputs logits; softmax is applied by the classifier (and inside the loss)."""

    def __init__(self, n_classes: int, image_size: int = 32, dropout: float = 0.5,
                 widths: Sequence[int] = (32, 64, 128), hidden: int = 256) -> None:
        super().__init__()
        if image_size % 8:
            raise ValueError(f"image_size must be a multiple of 8 for three 2x2 pools, got {image_size}")
        blocks: list[nn.Module] = []
        c_in = 3
        for c_out in widths:
            # padding 1 keeps the side, so only the pools shrink it: 32 -> 16 -> 8 -> 4, 128 * 4 * 4 = 2048
            blocks += [nn.Conv2d(c_in, c_out, 3, padding=1), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
                       nn.MaxPool2d(2, 2)]
            c_in = c_out
        self.features = nn.Sequential(*blocks)
        self.flat_features = c_in * (image_size // 2 ** len(widths)) ** 2
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(self.flat_features, hidden),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(hidden, n_classes),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    state = torch.load(str(path), map_location="cpu", weights_only=True)
    if isinstance(state, Mapping) and "state_dict" in state and isinstance(state["state_dict"], Mapping):
        state = state["state_dict"]
    if not isinstance(state, Mapping):
        raise ValueError("not a state dict")
    return dict(state)


def load_backbone_weights(model: nn.Module, path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load a local torchvision ResNet-18 state dict (.pth/.pt or .safetensors) into ``model``,
    keeping the new classification head. Never downloads anything. Returns what was loaded."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: pretrained weights file not found")
    try:
        state = _read_state_dict(path)
    except Exception as exc:
        raise ValueError(f"{path}: cannot read a state dict ({exc})") from None
    state = {k.removeprefix("module."): v for k, v in state.items() if not k.removeprefix("module.").startswith("fc.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("fc.")]
    if missing or unexpected:
        raise ValueError(
            f"{path}: not a ResNet-18 state dict (missing {missing[:3]}, unexpected {list(unexpected)[:3]})"
        )
    return {"file": path.name, "sha256": sha256_file(path), "tensors": len(state)}


def build_model(spec: Mapping[str, Any]) -> nn.Module:
    """A randomly initialised network from the ``params["model"]`` spec stored in a manifest."""
    kind = spec.get("kind")
    n_classes = int(spec["n_classes"])
    if kind == "cnn":
        return PaperCNN(n_classes, image_size=int(spec.get("image_size", 32)), dropout=float(spec.get("dropout", 0.5)))
    if kind == "resnet18":
        from torchvision.models import resnet18

        net = resnet18(weights=None, num_classes=n_classes)
        if float(spec.get("dropout", 0.0)) > 0:
            net.fc = nn.Sequential(nn.Dropout(float(spec["dropout"])), nn.Linear(net.fc.in_features, n_classes))
        return net
    raise ValueError(f"unknown classifier kind {kind!r} (choose from {', '.join(KINDS)})")


class CNNClassifier:
    """A trained network with its preprocessing: ``predict(images) -> (B, C)`` probabilities."""

    def __init__(self, model: nn.Module, preprocessing: Preprocessing, classes: Sequence[str],
                 mapping: Mapping[str, str] | None = None, manifest: Manifest | None = None,
                 device: str | torch.device = "cpu", batch_size: int = 256) -> None:
        self.device = torch.device(device)
        # channels-last: CPU max-pooling is ~10x faster in it, which halves the batch-1 latency
        self.model = model.to(self.device, memory_format=torch.channels_last).eval()
        self.preprocessing = preprocessing
        self.classes = list(classes)
        self.mapping = dict(mapping or {})
        self.manifest = manifest
        self.batch_size = batch_size

    @property
    def kind(self) -> str:
        return self.manifest.kind if self.manifest else "cnn"

    @torch.inference_mode()
    def logits(self, images: np.ndarray | Sequence[np.ndarray]) -> torch.Tensor:
        n = len(images)
        if n == 0:
            return torch.zeros(0, len(self.classes))
        out = []
        for start in range(0, n, self.batch_size):
            chunk = images[start:start + self.batch_size]
            x = self.preprocessing(chunk).to(self.device).contiguous(memory_format=torch.channels_last)
            out.append(self.model(x).float().cpu())
        return torch.cat(out)

    def predict(self, images: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        """RGB uint8 (B, H, W, 3) or a list of (H, W, 3) of any sizes -> float32 (B, C) probabilities."""
        return torch.softmax(self.logits(images), dim=1).numpy().astype(np.float32)

    def predict_labels(self, images: np.ndarray | Sequence[np.ndarray]) -> list[str]:
        return [self.classes[i] for i in self.predict(images).argmax(axis=1)]


def save_weights(model: nn.Module, path: Path) -> None:
    from safetensors.torch import save_file

    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(path), metadata={"format": "pt"})


def _network(folder: Path, manifest: Manifest, weights: str) -> nn.Module:
    """The manifest's network with the weights of file ``weights`` (relative to the artifact)."""
    if weights not in manifest.files:
        raise ArtifactError(f"{folder}: manifest lists no {weights}")
    spec = manifest.params.get("model")
    if not isinstance(spec, Mapping) or spec.get("kind") != manifest.kind:
        raise ArtifactError(f"{folder}: manifest params.model does not describe a {manifest.kind} network")
    if int(spec.get("n_classes", -1)) != len(manifest.classes):
        raise ArtifactError(
            f"{folder}: params.model.n_classes {spec.get('n_classes')} != {len(manifest.classes)} classes"
        )
    from safetensors.torch import load_file

    try:
        state = load_file(str(folder / weights))
    except Exception as exc:
        raise ArtifactError(f"{folder}: {weights} is not readable safetensors ({exc})") from None
    model = build_model(spec)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0:2]
        raise ArtifactError(f"{folder}: {weights} does not fit the {manifest.kind} network ({' '.join(first)})") from None
    return model


def _preprocessing(folder: Path, manifest: Manifest) -> Preprocessing:
    try:
        return Preprocessing.from_dict(manifest.preprocessing)
    except ValueError as exc:
        raise ArtifactError(f"{folder}: {exc}") from None


def load_classifier(folder: Path, manifest: Manifest, device: str = "cpu") -> CNNClassifier:
    """The artifact loader registered for ``cnn`` and ``resnet18``."""
    model = _network(folder, manifest, WEIGHTS)
    return CNNClassifier(model, _preprocessing(folder, manifest), manifest.classes, manifest.mapping, manifest,
                         device=device)


def load_committee(path: str | os.PathLike[str], device: str = "cpu") -> list[CNNClassifier]:
    """The artifact's own network and its committee's added members (same preprocessing and classes), for
    query by committee; an artifact trained without a committee raises ArtifactError."""
    folder = Path(path)
    manifest = read_manifest(folder)
    if manifest.kind not in KINDS:
        raise ArtifactError(f"{folder}: a {manifest.kind} artifact has no committee")
    files = committee_files(manifest)
    if not files:
        raise ArtifactError(f"{folder}: trained without a committee (training parameter committee 1)")
    pre = _preprocessing(folder, manifest)
    return [CNNClassifier(_network(folder, manifest, f), pre, manifest.classes, manifest.mapping, manifest,
                          device=device) for f in [WEIGHTS, *files]]


for _kind in KINDS:
    register_kind(_kind, load_classifier)
