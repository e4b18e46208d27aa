"""app.core.files.read_if_cached: the image route reads a hot frame on the event loop and a cold one in a thread."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from app.core.files import CACHED_READ_MAX, read_if_cached

needs_nowait = pytest.mark.skipif(not hasattr(os, "RWF_NOWAIT"), reason="RWF_NOWAIT is Linux only")


@needs_nowait
def test_a_file_in_the_page_cache_is_read_whole(tmp_path: Path) -> None:
    path = tmp_path / "frame.png"
    data = os.urandom(50_000)
    path.write_bytes(data)
    assert read_if_cached(path) == data
    (tmp_path / "empty").write_bytes(b"")
    assert read_if_cached(tmp_path / "empty") == b""


@needs_nowait
def test_a_file_not_in_the_page_cache_is_left_to_the_caller(tmp_path: Path) -> None:
    path = tmp_path / "cold.png"
    path.write_bytes(os.urandom(200_000))
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)  # written back, so the kernel may drop the cached pages
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)
    if read_if_cached(path) is not None:
        pytest.skip("this file system keeps the pages (tmpfs, overlay): nothing to evict")
    assert read_if_cached(path) is None


def test_large_and_missing_files(tmp_path: Path) -> None:
    big = tmp_path / "big"
    big.write_bytes(b"x" * (CACHED_READ_MAX + 1))
    assert read_if_cached(big) is None
    with pytest.raises(FileNotFoundError):
        read_if_cached(tmp_path / "missing.png")
