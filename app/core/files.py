"""Writing files and folders so that a reader sees the whole thing or nothing (temporary name, then rename), and
reading a small file on the event loop when the page cache already holds it.

The app writes through the policy library's helper (`policy.atomic`: ``atomic_path`` gives a hidden temporary
path beside the destination and renames it over the destination when the block succeeds); classifiers keeps
its own copy because the two libraries share no code. This module adds what only the app writes.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from policy.atomic import atomic_path, swap_in, temp_beside, write_text_atomic

__all__ = ["atomic_path", "copy_folder", "move_folder", "read_if_cached", "swap_in", "temp_beside",
           "write_bytes_atomic", "write_json_atomic", "write_text_atomic"]
CACHED_READ_MAX = 1 << 20  # larger files go to the thread pool anyway


def read_if_cached(path: Path) -> bytes | None:
    """The whole file if the page cache holds all of it, else None (the caller reads it in a thread).

    `preadv` with RWF_NOWAIT (Linux 4.14+) answers EAGAIN instead of waiting for the disk, so an event loop can
    serve a hot file without a thread-pool round trip and never stalls on a cold one. Raises OSError (e.g.
    FileNotFoundError) as open() would; None also where the flag is not supported."""
    flag = getattr(os, "RWF_NOWAIT", None)
    if flag is None:
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        size = os.fstat(fd).st_size
        if size > CACHED_READ_MAX:
            return None
        buf = bytearray(size)
        try:
            n = os.preadv(fd, [buf], 0, flag) if size else 0
        except OSError:  # not cached (EAGAIN: BlockingIOError), or a file system without the flag
            return None
        return bytes(buf) if n == size else None
    finally:
        os.close(fd)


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
