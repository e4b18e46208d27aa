"""Writing files and folders so that a reader sees the whole thing or nothing (temporary name, then rename).

The app's one atomic-write helper (the libraries policy and classifiers each have their own, policy/atomic.py
and classifiers/atomic.py, as they share no code): ``atomic_path`` gives a hidden temporary path beside the
destination and renames it over the destination when the block succeeds.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def temp_beside(dest: Path, tag: str = "tmp") -> Path:
    """A hidden name beside ``dest`` that no other process or call uses."""
    return dest.with_name(f".{dest.name}.{tag}-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def swap_in(tmp: Path, dest: Path) -> None:
    """Put the finished ``tmp`` at ``dest``: a file replaces a file in one rename; an existing folder is renamed
    away first and removed once ``tmp`` is in its place."""
    if tmp.is_dir() and (dest.exists() or dest.is_symlink()):
        old = temp_beside(dest, "old")
        os.replace(dest, old)
        os.replace(tmp, dest)
        _remove(old)
    else:
        os.replace(tmp, dest)


@contextmanager
def atomic_path(dest: Path, *, folder: bool = False) -> Iterator[Path]:
    """A temporary path beside ``dest`` for the block to write at (made as an empty folder with ``folder``):
    swapped in at ``dest`` when the block ends, removed when it raises. Missing parents are created."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_beside(dest)
    if folder:
        tmp.mkdir()
    try:
        yield tmp
        swap_in(tmp, dest)
    except BaseException:
        _remove(tmp)
        raise


def write_bytes_atomic(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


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
