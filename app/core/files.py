"""Writing files and folders so that a reader sees the whole thing or nothing (temporary name, then rename)."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any


def write_text_atomic(path: Path, text: str) -> None:
    """Write text through a hidden temporary file beside `path`, then one rename (parents are created)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json_atomic(path: Path, data: Any, indent: int | None = 1) -> None:
    write_text_atomic(path, json.dumps(data, indent=indent) + "\n")


def copy_folder(src: Path, dest: Path) -> None:
    """Copy the folder src to dest through a hidden temporary name beside dest: dest appears whole or not at all."""
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    shutil.rmtree(tmp)
    try:
        shutil.copytree(src, tmp)
        tmp.rename(dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def move_folder(src: Path, dest: Path) -> None:
    """Rename src to dest; across filesystems (a separate mount) copy it in whole first, then remove src."""
    try:
        src.rename(dest)
    except OSError:
        copy_folder(src, dest)
        shutil.rmtree(src, ignore_errors=True)
