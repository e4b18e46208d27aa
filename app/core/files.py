"""Writing files and folders so that a reader sees the whole thing or nothing (temporary name, then rename).

The app writes through the policy library's helper (`policy.atomic`: ``atomic_path`` gives a hidden temporary
path beside the destination and renames it over the destination when the block succeeds); classifiers keeps
its own copy because the two libraries share no code. This module adds what only the app writes.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from policy.atomic import atomic_path, swap_in, temp_beside, write_text_atomic

__all__ = ["atomic_path", "copy_folder", "move_folder", "swap_in", "temp_beside", "write_bytes_atomic",
           "write_json_atomic", "write_text_atomic"]


def write_bytes_atomic(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(path: Path, data: Any, indent: int | None = 1) -> None:
    write_text_atomic(path, json.dumps(data, indent=indent) + "\n")


def copy_folder(src: Path, dest: Path) -> None:
    """Copy the folder src to dest (a new path): dest appears whole or not at all."""
    if dest.exists():
        raise FileExistsError(f"{dest}: exists already")
    with atomic_path(dest) as tmp:  # copytree makes the folder
        shutil.copytree(src, tmp)


def move_folder(src: Path, dest: Path) -> None:
    """Rename src to dest; across filesystems (a separate mount) copy it in whole first, then remove src."""
    try:
        src.rename(dest)
    except OSError:
        copy_folder(src, dest)
        shutil.rmtree(src, ignore_errors=True)
