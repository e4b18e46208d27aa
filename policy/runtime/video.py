"""Episode videos with the label and the triple of the current control step drawn on every frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

# one colour per label letter, shared with the plots on the result page (tab10-like, readable on white)
LABEL_COLOURS: dict[str, tuple[int, int, int]] = {
    "I": (31, 119, 180), "N": (44, 160, 44), "G": (148, 103, 189), "S": (255, 127, 14), "C": (214, 39, 40),
    "E": (127, 127, 127),
}


def overlay(frame: np.ndarray, lines: list[str], colour: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    """`frame` (H, W, 3) uint8 with a band at the top holding `lines` (white text on the label's colour)."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(np.ascontiguousarray(frame))
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default()
    line_h = 11
    band = line_h * len(lines) + 4
    draw.rectangle([0, 0, img.width, band], fill=colour)
    for i, text in enumerate(lines):
        draw.text((3, 2 + i * line_h), text, fill=(255, 255, 255), font=font)
    return np.asarray(img)


def caption(mode_title: str, label: str | None, confidence: float | None, triple: str, nfe: int,
            t: int) -> list[str]:
    who = f"label {label}" if label is not None else "fixed budget"
    conf = f" ({confidence:.2f})" if confidence is not None else ""
    return [f"{mode_title}  t={t}", f"{who}{conf}  {triple}  NFE {nfe}"]


def write_episode_video(frames: list[np.ndarray], path: Path, fps: int) -> None:
    from policy.evaluate import write_video  # H.264 via PyAV, temporary name then rename

    write_video(frames, path, fps)
