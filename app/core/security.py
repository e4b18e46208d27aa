"""Passwords (argon2 via pwdlib), random tokens and the CSRF token tied to a session."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from functools import lru_cache

from pwdlib import PasswordHash
from pwdlib.hashers.argon2 import Argon2Hasher

SESSION_COOKIE = "dasip_session"
CSRF_HEADER = "X-CSRF-Token"
TOKEN_PREFIX = "dsp_"  # personal API tokens start with this, so a leaked one is easy to spot
MIN_PASSWORD_LENGTH = 8
MAX_PASSWORD_LENGTH = 1024  # a bound for request bodies; argon2 itself takes any length


@lru_cache(maxsize=1)
def _hasher() -> PasswordHash:
    # argon2id with OWASP's recommended minimum (19 MiB, 2 passes, 1 lane): ~0.1 s here. pwdlib's default
    # (64 MiB, 3 passes, 4 lanes) took ~0.8 s a login on this shared 2-core machine. Hashes keep their
    # parameters, so old ones still verify if these change.
    return PasswordHash((Argon2Hasher(time_cost=2, memory_cost=19456, parallelism=1),))


# A fixed hash to verify against when the user does not exist, so both cases take the same time.
_DUMMY_HASH: str | None = None


def hash_password(password: str) -> str:
    return _hasher().hash(password)


def verify_password(password: str, password_hash: str | None) -> bool:
    global _DUMMY_HASH
    if password_hash is None:
        if _DUMMY_HASH is None:
            _DUMMY_HASH = hash_password(secrets.token_hex(16))
        _hasher().verify(password, _DUMMY_HASH)
        return False
    try:
        return _hasher().verify(password, password_hash)
    except Exception:  # a malformed stored hash is a failed login, not a crash
        return False


def new_token(prefix: str = "") -> str:
    return prefix + secrets.token_urlsafe(32)


def token_hash(raw: str) -> str:
    """What the DB stores for a session or API token: a lookup needs the raw token."""
    return hashlib.sha256(raw.encode()).hexdigest()


def csrf_for(raw_session_token: str) -> str:
    """The CSRF token of a session, derived from the cookie value (never stored, cannot reveal the cookie)."""
    return hashlib.sha256(b"dasip-csrf:" + raw_session_token.encode()).hexdigest()


def same(a: str | None, b: str | None) -> bool:
    return a is not None and b is not None and hmac.compare_digest(a.encode(), b.encode())


def generate_password() -> str:
    return secrets.token_urlsafe(12)
