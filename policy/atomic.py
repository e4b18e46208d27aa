"""Writing a file or a folder so that a reader sees the old one or the whole new one, never a half-written mix.

The one way this library writes outputs in place: the new content goes to a hidden temporary name beside the
destination (same folder, so the rename stays on one file system), then it is renamed over the destination.

    with atomic_path(out / "result.json") as tmp:     # a file: write it at tmp
        tmp.write_text(text)
    with atomic_path(out / "ckpt", folder=True) as tmp:   # a folder: tmp exists, fill it
        ...
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def temp_beside(dest: Path, tag: str = "tmp") -> Path:
    """A hidden name beside ``dest`` that no other process or call uses."""
    return dest.with_name(f".{dest.name}.{tag}-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def swap_in(tmp: Path, dest: Path) -> None:
    """Put the finished ``tmp`` at ``dest``. A file replaces a file in one rename; a folder cannot be renamed over
    a folder, so an existing ``dest`` is renamed away first and removed once ``tmp`` is in its place."""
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


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
