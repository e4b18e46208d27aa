"""Frame images, stored once: content-addressed files frames/<sha[:2]>/<sha>.<png|jpg> under the data dir.

Small frames (the simulators' 96x96) are kept lossless as PNG; large ones as JPEG. Paths are built only from a
hash and an extension that were checked here, never from anything a request sent.
"""

from __future__ import annotations

import hashlib
import io
import re
from pathlib import Path

import numpy as np
from PIL import Image

from app.core.files import write_bytes_atomic

PNG_MAX_SIDE = 256
JPEG_QUALITY = 92
_HASH_RE = re.compile(r"^[0-9a-f]{64}$")
EXTENSIONS = {"png": "image/png", "jpg": "image/jpeg"}


def encode(image: np.ndarray) -> tuple[bytes, str]:
    """(file bytes, extension) for an (H, W, 3) uint8 image."""
    arr = np.ascontiguousarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"a frame image must be (H, W, 3) uint8, got {arr.shape} {arr.dtype}")
    pil = Image.fromarray(arr, "RGB")
    buf = io.BytesIO()
    if max(arr.shape[:2]) <= PNG_MAX_SIDE:
        pil.save(buf, format="PNG", optimize=False, compress_level=6)
        return buf.getvalue(), "png"
    pil.save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue(), "jpg"


def image_path(frames_dir: Path, image_hash: str, ext: str) -> Path:
    if not _HASH_RE.match(image_hash) or ext not in EXTENSIONS:
        raise ValueError(f"not a frame image reference: {image_hash!r}.{ext!r}")
    return frames_dir / image_hash[:2] / f"{image_hash}.{ext}"


def store_image(frames_dir: Path, image: np.ndarray) -> tuple[str, str, bool]:
    """Write the image once; returns (sha256, extension, whether the file is new)."""
    data, ext = encode(image)
    digest = hashlib.sha256(data).hexdigest()
    path = image_path(frames_dir, digest, ext)
    if path.exists():
        return digest, ext, False
    write_bytes_atomic(path, data)  # a reader sees the whole file or none
    return digest, ext, True


def load_image(frames_dir: Path, image_hash: str, ext: str) -> np.ndarray:
    with Image.open(image_path(frames_dir, image_hash, ext)) as im:
        return np.asarray(im.convert("RGB"))
