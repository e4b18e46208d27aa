"""A process-local cache of verified credentials, so that checking who sent a request needs no database query.

Each web server process keeps, per credential (the sha256 of an API token or a session cookie, the value the
database stores), what the database said about it: the user, the role, the session's expiry, the CSRF token.
An entry is used only while

- the **auth epoch** is the one seen when its lookup began. The epoch is the file `auth-epoch` in the data dir;
  every change of who may do what (a token revoked, a logout, a session ended, an account deactivated, a role or
  a password changed) rewrites it after its transaction commits (`AuthCache.changed`). Each request stats the
  file (a microsecond), so every process that shares the data dir (the `--workers` of `dasip serve`, servers on
  other machines with the data dir on a shared mount) drops its entries at its next request. A lookup that
  raced a change carries the older epoch and is never used;
- it is younger than `ttl_s` (5 s): the bound for what the epoch cannot see (a mount whose attribute cache
  hides the new file for a few seconds, a row changed by hand in the database).

Unknown or refused credentials are not cached: they go to the database every time.
"""

from __future__ import annotations

import logging
import os
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)
EPOCH_FILE = "auth-epoch"
TTL_S = 5.0
MAX_ENTRIES = 20_000


@dataclass(frozen=True)
class Entry:
    value: Any  # what the caller stored (app.services.users keeps its AuthUser and the expiry there)
    epoch: tuple
    at: float  # time.monotonic() of the lookup


class AuthCache:
    """`epoch()` before a lookup, `put(key, value, epoch)` after it, `get(key)` on the next request."""

    def __init__(self, epoch_path: Path | None, ttl_s: float = TTL_S) -> None:
        self.epoch_path = epoch_path
        self.ttl_s = ttl_s
        self._entries: dict[str, Entry] = {}
        self._local = 0  # changes made by this process (covers a data dir whose epoch file cannot be written)
        self._lock = threading.Lock()

    def epoch(self) -> tuple:
        if self.epoch_path is None:
            return (self._local,)
        try:
            st = os.stat(self.epoch_path)
        except OSError:
            return (self._local, None)
        return (self._local, st.st_ino, st.st_mtime_ns, st.st_ctime_ns, st.st_size)

    def get(self, key: str) -> Any | None:
        entry = self._entries.get(key)
        if entry is None:
            return None
        if time.monotonic() - entry.at > self.ttl_s or entry.epoch != self.epoch():
            self._entries.pop(key, None)
            return None
        return entry.value

    def put(self, key: str, value: Any, epoch: tuple) -> None:
        with self._lock:
            if len(self._entries) >= MAX_ENTRIES:
                self._entries.clear()
            self._entries[key] = Entry(value, epoch, time.monotonic())

    def changed(self) -> None:
        """Who may do what has changed: forget every entry, here and in every process that reads the epoch."""
        with self._lock:
            self._local += 1
            self._entries.clear()
        if self.epoch_path is not None:
            # A new file under a new name renamed over the old one: a new inode and mtime, seen by every stat.
            tmp = self.epoch_path.with_name(f".{EPOCH_FILE}.{os.getpid()}.{secrets.token_hex(4)}")
            try:
                self.epoch_path.parent.mkdir(parents=True, exist_ok=True)
                tmp.write_text(secrets.token_hex(8))
                os.replace(tmp, self.epoch_path)
            except OSError as exc:  # the change is committed: other processes see it within ttl_s
                tmp.unlink(missing_ok=True)
                log.warning("cannot write %s (%s): other processes keep cached logins up to %.0f s",
                            self.epoch_path, exc, self.ttl_s)
