"""SQLite writers of every process queue on one file lock (app.core.db._WriterFileLock) for the length of a write
transaction, so a second server process waits in the kernel instead of SQLite's sleeping busy handler."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from sqlalchemy import text

from app.core.db import Database

fcntl = pytest.importorskip("fcntl")


def _try_lock(path: Path) -> bool:
    fd = os.open(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return True
    except BlockingIOError:
        return False
    finally:
        os.close(fd)


def test_a_write_transaction_holds_the_lock_and_a_read_does_not(tmp_path: Path) -> None:
    db = Database(f"sqlite:///{tmp_path / 'studio.db'}")
    lock = tmp_path / "studio.db.write-lock"
    try:
        with db.write() as session:
            session.execute(text("CREATE TABLE t (x INTEGER)"))
            assert not _try_lock(lock)  # another open of the file (another process) must wait
        assert _try_lock(lock)
        with db.read() as session:
            session.execute(text("SELECT count(*) FROM t"))
            assert _try_lock(lock)
        with pytest.raises(RuntimeError), db.write() as session:  # a failed transaction lets go too
            raise RuntimeError("boom")
        assert _try_lock(lock)
    finally:
        db.dispose()


def test_a_forked_child_takes_the_lock_itself(tmp_path: Path) -> None:
    db = Database(f"sqlite:///{tmp_path / 'studio.db'}")
    with db.write() as session:  # the parent's descriptor is open before the fork
        session.execute(text("CREATE TABLE t (x INTEGER)"))
    held_r, held_w = os.pipe()  # child -> parent: "I hold it"
    go_r, go_w = os.pipe()  # parent -> child: "let go"
    pid = os.fork()
    if pid == 0:  # the child holds a write transaction until the parent has looked
        try:
            with db.write() as session:
                session.execute(text("INSERT INTO t VALUES (1)"))
                os.write(held_w, b"held")
                os.read(go_r, 1)
        finally:
            os._exit(0)
    try:
        assert os.read(held_r, 4) == b"held"
        assert not _try_lock(tmp_path / "studio.db.write-lock")
        # with the descriptor it inherited, the child would hold the parent's own lock: the parent's descriptor
        # would then lock at once, and both would write
        with pytest.raises(BlockingIOError):
            fcntl.flock(db._file_lock._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    finally:
        os.write(go_w, b"x")
        os.waitpid(pid, 0)
        db.dispose()
    assert _try_lock(tmp_path / "studio.db.write-lock")
