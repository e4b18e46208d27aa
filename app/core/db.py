"""Database engines, transactions and migrations.

SQLite (default): WAL, busy_timeout, foreign keys on, and `BEGIN IMMEDIATE` for every write transaction, so a
read-then-write transaction never fails with "database is locked" halfway (FACTS.md). PostgreSQL: row locks
(`SELECT ... FOR UPDATE`) where a transaction reads what it then changes; unique constraints catch the rest and
`Database.write` retries those transactions.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

try:
    import fcntl
except ImportError:  # not on Windows
    fcntl = None  # type: ignore[assignment]

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy.engine import Engine
from sqlalchemy.exc import DBAPIError, IntegrityError, OperationalError
from sqlmodel import Session

from app.core.auth_cache import EPOCH_FILE, AuthCache
from app.core.config import Settings

log = logging.getLogger(__name__)
T = TypeVar("T")

MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"
SQLITE_BUSY_TIMEOUT_MS = 10_000
_IMMEDIATE = "dasip_immediate"


class DatabaseError(Exception):
    """The database cannot be opened or migrated; the message says which and why."""


def _sqlite_engine(url: str) -> Engine:
    engine = sa.create_engine(
        url,
        connect_args={"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_MS / 1000},
        pool_size=20,
        max_overflow=20,
        pool_timeout=30,
    )

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record) -> None:  # type: ignore[no-untyped-def]
        # Autocommit at the driver level: SQLAlchemy's "begin" hook below emits BEGIN itself.
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute("PRAGMA synchronous=NORMAL")  # safe with WAL; a crash may lose the last commits, never corrupt
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn) -> None:  # type: ignore[no-untyped-def]
        immediate = conn.get_execution_options().get(_IMMEDIATE, False)
        # on the driver's connection: SQLAlchemy's execution path costs more than the BEGIN (every request has one)
        conn.connection.driver_connection.execute("BEGIN IMMEDIATE" if immediate else "BEGIN")

    return engine


def make_engine(url: str) -> Engine:
    if url.startswith("sqlite"):
        if url.startswith("sqlite:///") and url != "sqlite:///:memory:":
            Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
        return _sqlite_engine(url)
    return sa.create_engine(url, pool_size=20, max_overflow=20, pool_pre_ping=True, pool_timeout=30)


def _retryable(exc: Exception) -> bool:
    """Races another transaction can win: a unique-key collision, a deadlock, a serialization failure."""
    if isinstance(exc, IntegrityError):
        return True
    if isinstance(exc, OperationalError | DBAPIError):
        code = getattr(getattr(exc, "orig", None), "sqlstate", None)
        return code in ("40001", "40P01")  # serialization_failure, deadlock_detected
    return False


class _WriterFileLock:
    """An exclusive flock on `<database file>.write-lock`, held for one write transaction (callers hold the
    process's own write lock first, so one thread of a process takes it at a time). No file (an in-memory
    database, a folder that cannot be written, a platform without fcntl): a no-op, and SQLite's busy_timeout
    alone orders the writers, as before."""

    def __init__(self, url: str) -> None:
        self._fd: int | None = None
        self._pid = 0
        memory = url in ("sqlite://", "sqlite:///:memory:")
        self._path = None if memory or fcntl is None else Path(url.removeprefix("sqlite:///") + ".write-lock")

    def __enter__(self) -> None:
        # a forked child must open its own: an inherited descriptor shares the parent's lock
        if self._path is not None and (self._fd is None or self._pid != os.getpid()):
            try:
                self._fd, self._pid = os.open(self._path, os.O_RDWR | os.O_CREAT, 0o600), os.getpid()
            except OSError as exc:
                log.warning("no writer lock file %s (%s): SQLite's busy handler orders the writers", self._path, exc)
                self._path = None
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_EX)

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)


class Database:
    """One engine per URL. `read()` for plain reads, `write()` / `run_write()` for every change."""

    def __init__(self, url: str, epoch_path: Path | None = None) -> None:
        self.url = url
        self.engine = make_engine(url)
        self.is_sqlite = url.startswith("sqlite")
        # Same pool, but write transactions start with BEGIN IMMEDIATE on SQLite.
        self._write_engine = self.engine.execution_options(**{_IMMEDIATE: True}) if self.is_sqlite else self.engine
        # SQLite has one writer at a time anyway. Threads of this process queue here (in order) instead of in
        # SQLite's busy handler, which polls with growing sleeps and starves some waiters for seconds.
        # busy_timeout still covers writers in other processes (the CLI, a job worker).
        self._write_lock = threading.Lock() if self.is_sqlite else None
        # Writers in other processes (`dasip serve --workers N`, the job worker, the CLI) queue on a file lock
        # beside the database: a blocked flock wakes the moment it is released, where SQLite's busy handler
        # sleeps and polls (its waits, up to seconds, were the p99 of two server processes).
        self._file_lock = _WriterFileLock(url) if self.is_sqlite else None
        # Per-database caches of things that never change once written (e.g. an episode's frame list).
        self.cache: dict[str, dict] = {}
        # Verified logins of this process (app.core.auth_cache); the epoch file lives in the data dir.
        self.auth_cache = AuthCache(epoch_path)

    @contextlib.contextmanager
    def read(self) -> Iterator[Session]:
        """A session for reads; whatever it changed is rolled back. Loaded objects stay usable afterwards."""
        with Session(self.engine, expire_on_commit=False, autoflush=False) as session:
            try:
                yield session
            finally:
                session.expunge_all()  # a rollback would expire them
                session.rollback()

    @contextlib.contextmanager
    def write(self) -> Iterator[Session]:
        """One transaction: committed when the block ends, rolled back on any exception."""
        lock = self._write_lock or contextlib.nullcontext()
        file_lock = self._file_lock or contextlib.nullcontext()
        with lock, file_lock, Session(self._write_engine, expire_on_commit=False) as session:
            try:
                yield session
                session.commit()
            except BaseException:
                session.rollback()
                raise

    def run_write(self, fn: Callable[[Session], T], attempts: int = 8) -> T:
        """Run `fn` in one write transaction, again from the start if a concurrent transaction won a race."""
        for attempt in range(attempts):
            try:
                with self.write() as session:
                    return fn(session)
            except (IntegrityError, OperationalError, DBAPIError) as exc:
                if attempt == attempts - 1 or not _retryable(exc):
                    raise
                time.sleep(0.002 * (attempt + 1))
        raise AssertionError("unreachable")

    def without_flush_wait(self, session: Session) -> None:
        """PostgreSQL: this transaction's COMMIT returns without waiting for its WAL record to reach the disk
        (`synchronous_commit = off`, for this transaction only). A crash may then lose it, never corrupt
        anything: only for writes that may be lost, such as a queue lease (the frame is offered again). SQLite
        (WAL, synchronous=NORMAL) already commits without a sync."""
        if not self.is_sqlite:
            session.connection().connection.driver_connection.execute("SET LOCAL synchronous_commit TO OFF")

    def refresh_statistics(self, tables: tuple[str, ...]) -> None:
        """PostgreSQL: ANALYZE these tables now, after a bulk write. A freshly imported project has no planner
        statistics until autovacuum gets round to it, and meanwhile the queue's queries run as nested loops over
        every frame (measured: 126 ms a `next` candidate at 3000 frames, 0.1 ms after ANALYZE). SQLite plans
        these queries from their indexes alone: nothing to do."""
        if self.is_sqlite:
            return
        try:
            with self.engine.begin() as conn:
                for table in tables:
                    conn.exec_driver_sql(f'ANALYZE "{table}"')  # names from the code, never from a request
        except DBAPIError as exc:  # the write it follows is committed: slower plans, not a failure
            log.warning("ANALYZE %s failed (%s): autovacuum will refresh the statistics later",
                        ", ".join(tables), " ".join(str(exc.orig).split()))

    def dispose(self) -> None:
        self.engine.dispose()


_databases: dict[str, Database] = {}
_lock = threading.Lock()


def get_database(settings: Settings) -> Database:
    """The process-wide Database for the settings' URL (engines and pools are shared). The first settings given
    for a URL decide where its auth epoch lives (`DATA_DIR/auth-epoch`): one process serves one data dir."""
    with _lock:
        db = _databases.get(settings.database_url)
        if db is None:
            db = _databases[settings.database_url] = Database(settings.database_url,
                                                               settings.data_dir / EPOCH_FILE)
        return db


def forget_databases() -> None:
    """Tests drop their databases: close the pools first."""
    with _lock:
        for db in _databases.values():
            db.dispose()
        _databases.clear()


def alembic_config(database_url: str):  # type: ignore[no-untyped-def]
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", database_url.replace("%", "%%"))
    cfg.attributes["configure_logger"] = False
    return cfg


def migrate(settings: Settings) -> None:
    """Bring the database to the newest migration (idempotent; run on every start)."""
    from alembic import command

    if settings.data_dir.exists() and not settings.data_dir.is_dir():
        raise DatabaseError(f"DASIP_DATA_DIR {settings.data_dir}: is a file, not a folder")
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    try:
        db = get_database(settings)
    except sa.exc.ArgumentError as exc:  # also NoSuchModuleError: an unknown dialect or driver
        raise DatabaseError(f"DASIP_DATABASE_URL {settings.database_url!r}: not a database URL the studio can use "
                            f"(sqlite:///PATH or postgresql+psycopg://...): {exc}") from None
    try:
        with db.engine.begin() as conn:
            cfg = alembic_config(settings.database_url)
            cfg.attributes["connection"] = conn
            command.upgrade(cfg, "head")
    except OperationalError as exc:
        reason = " ".join(str(exc.orig).split())  # drivers put hints on extra lines: keep the message one line
        raise DatabaseError(f"cannot open the database {settings.database_url!r}: {reason}") from exc
