"""Accounts, login sessions, personal API tokens and login throttling."""

from __future__ import annotations

import datetime as dt
import hashlib
import re
from dataclasses import dataclass

from sqlalchemy import bindparam, delete, func, text, update
from sqlmodel import Session, select

from app.core import security
from app.core.db import Database
from app.models import ROLE_RANK, ApiToken, AuthSession, LoginFailure, Role, User, utcnow
from app.services.errors import Conflict, Invalid, NotAuthenticated, NotFound, Throttled

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
TOKEN_TOUCH_S = 60  # write a token's last_used_at at most this often


@dataclass(frozen=True)
class AuthUser:
    """Who made a request, detached from any DB session."""

    id: int
    name: str
    role: Role
    is_simulated: bool
    via: str  # "session" or "token"
    session_id: int | None = None
    csrf_token: str | None = None  # only for session (cookie) logins

    def has_role(self, role: Role) -> bool:
        return ROLE_RANK[self.role] >= ROLE_RANK[role]


def parse_role(role: str) -> Role:
    try:
        return Role(role)
    except ValueError:
        raise Invalid(f"role: {role!r} is not one of {', '.join(r.value for r in Role)}") from None


def check_name(name: str) -> str:
    if not NAME_RE.match(name or ""):
        raise Invalid(f"name: {name!r} must be 1-64 letters, digits, '_', '.' or '-' and start with a letter or digit")
    return name


def check_password(password: str) -> str:
    if len(password or "") < security.MIN_PASSWORD_LENGTH:
        raise Invalid(f"password: needs at least {security.MIN_PASSWORD_LENGTH} characters")
    return password


def get_user_by_name(session: Session, name: str) -> User:
    user = session.exec(select(User).where(User.name == name)).first()
    if user is None:
        raise NotFound(f"no user named {name!r}")
    return user


def create_user(
    db: Database, name: str, role: str | Role, password: str | None, *, simulated: bool = False
) -> User:
    """A new account. `password` None makes an account that cannot log in (simulated users, token-only scripts)."""
    check_name(name)
    role = parse_role(str(role))
    pw_hash = security.hash_password(check_password(password)) if password is not None else None

    def tx(session: Session) -> User:
        if session.exec(select(User.id).where(func.lower(User.name) == name.lower())).first() is not None:
            raise Conflict(f"a user named {name!r} exists already")
        user = User(name=name, role=role.value, password_hash=pw_hash, is_simulated=simulated)
        session.add(user)
        session.flush()
        return user

    return db.run_write(tx)


def list_users(db: Database) -> list[User]:
    with db.read() as session:
        return list(session.exec(select(User).order_by(User.name)).all())


def _revoke_sessions(session: Session, user_id: int, keep: int | None = None) -> None:
    stmt = update(AuthSession).where(AuthSession.user_id == user_id, AuthSession.revoked_at.is_(None))
    if keep is not None:
        stmt = stmt.where(AuthSession.id != keep)
    session.execute(stmt.values(revoked_at=utcnow()))


def _revoke_tokens(session: Session, user_id: int) -> int:
    """Revoke every live API token of the user; returns how many."""
    result = session.execute(
        update(ApiToken).where(ApiToken.user_id == user_id, ApiToken.revoked_at.is_(None)).values(revoked_at=utcnow())
    )
    return int(result.rowcount or 0)


def _active_tokens(session: Session, user_id: int) -> int:
    return session.exec(
        select(func.count()).select_from(ApiToken).where(ApiToken.user_id == user_id, ApiToken.revoked_at.is_(None))
    ).one()


@dataclass(frozen=True)
class TokenCount:
    """What a password change did to the user's API tokens."""

    revoked: int
    active: int


def update_user(
    db: Database,
    user_id: int,
    *,
    role: str | None = None,
    is_active: bool | None = None,
    password: str | None = None,
    revoke_tokens: bool = False,
) -> User:
    """Admin changes. A new password or deactivation ends every session of the user; deactivation also revokes
    their API tokens, a new password only with `revoke_tokens` (a script's token is not a password)."""
    new_role = parse_role(role) if role is not None else None
    pw_hash = security.hash_password(check_password(password)) if password is not None else None

    def tx(session: Session) -> User:
        user = session.get(User, user_id)
        if user is None:
            raise NotFound(f"no user with id {user_id}")
        if new_role is not None:
            if user.role == Role.admin and new_role != Role.admin:
                _keep_one_admin(session, user.id)
            user.role = new_role.value
        if is_active is not None:
            if not is_active and user.role == Role.admin:
                _keep_one_admin(session, user.id)
            user.is_active = is_active
            if not is_active:
                _revoke_sessions(session, user.id)
                # An inactive user's tokens are refused anyway; revoked, they stay dead after a reactivation.
                _revoke_tokens(session, user.id)
        if pw_hash is not None:
            user.password_hash = pw_hash
            user.password_changed_at = utcnow()
            _revoke_sessions(session, user.id)
            if revoke_tokens:
                _revoke_tokens(session, user.id)
        session.add(user)
        return user

    user = db.run_write(tx)
    db.auth_cache.changed()  # a role, the active flag or the sessions changed
    return user


def _keep_one_admin(session: Session, leaving: int) -> None:
    others = session.exec(
        select(func.count()).select_from(User).where(
            User.role == Role.admin.value, User.is_active.is_(True), User.id != leaving
        )
    ).one()
    if others == 0:
        raise Conflict("this is the last active admin: make another admin first")


# --- login, sessions, throttling ---


def _failures(session: Session, username: str, ip: str, since: dt.datetime) -> int:
    return session.exec(
        select(func.count()).select_from(LoginFailure).where(
            LoginFailure.username == username.lower(), LoginFailure.ip == ip, LoginFailure.at > since
        )
    ).one()


def _lock_account_ip(session: Session, username: str, ip: str) -> None:
    """Serialize the attempts of one (account, IP) inside their transactions.

    SQLite runs one write transaction at a time already (BEGIN IMMEDIATE). PostgreSQL takes a transaction-level
    advisory lock on a hash of the pair: there is no row to lock before the first attempt is stored.
    """
    if session.get_bind().dialect.name != "postgresql":
        return
    digest = hashlib.sha256(f"dasip-login\0{username}\0{ip}".encode()).digest()
    session.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": int.from_bytes(digest[:8], "big", signed=True)})


def _claim_attempt(db: Database, username: str, ip: str, *, now: dt.datetime, since: dt.datetime,
                   failures_allowed: int) -> bool:
    """Count this attempt before its password is checked, in one transaction: False when the account+IP has
    used up its attempts. Parallel logins cannot all read "9 failures" and all go on to check a password."""

    def tx(session: Session) -> bool:
        _lock_account_ip(session, username, ip)
        if _failures(session, username, ip, since) >= failures_allowed:
            return False
        session.add(LoginFailure(username=username, ip=ip, at=now))
        # Old attempts are useless: keep the table small.
        session.execute(delete(LoginFailure).where(LoginFailure.at < since))
        return True

    return db.run_write(tx)


def login(
    db: Database,
    username: str,
    password: str,
    *,
    ip: str,
    user_agent: str = "",
    session_days: int = 14,
    failures_allowed: int = 10,
    window_s: int = 15 * 60,
) -> tuple[str, AuthUser]:
    """Check the password; return the raw session token (for the cookie) and the user.

    After `failures_allowed` failures for this account from this IP within `window_s`, every attempt is refused
    with Throttled (429) until the window has passed, even with the right password. Each attempt is recorded
    before its password is checked (`_claim_attempt`), so at most `failures_allowed` checks run in a window
    however many arrive at once; a success removes the account+IP's records, its own included.
    """
    now = utcnow()
    since = now - dt.timedelta(seconds=window_s)
    key = (username or "").lower()[:64]
    ip = ip[:64]
    if not _claim_attempt(db, key, ip, now=now, since=since, failures_allowed=failures_allowed):
        raise Throttled("too many failed logins: try again later", retry_after=window_s)
    with db.read() as session:
        user = session.exec(select(User).where(func.lower(User.name) == key)).first()
    ok = security.verify_password(password or "", user.password_hash if user else None)
    if not ok or user is None or not user.is_active:
        raise NotAuthenticated("wrong user name or password")  # the claimed attempt stays: one failure
    raw = security.new_token()

    def start(session: Session) -> int:
        session.execute(delete(LoginFailure).where(LoginFailure.username == key, LoginFailure.ip == ip))
        row = AuthSession(
            token_hash=security.token_hash(raw),
            user_id=user.id,
            expires_at=now + dt.timedelta(days=session_days),
            ip=ip[:64],
            user_agent=(user_agent or "")[:255],
        )
        session.add(row)
        session.flush()
        return row.id

    session_id = db.run_write(start)
    return raw, _auth_user(user, "session", session_id, security.csrf_for(raw))


def _auth_user(user: User, via: str, session_id: int | None = None, csrf: str | None = None) -> AuthUser:
    return AuthUser(
        id=user.id,
        name=user.name,
        role=Role(user.role),
        is_simulated=user.is_simulated,
        via=via,
        session_id=session_id,
        csrf_token=csrf,
    )


_USER_COLUMNS = (User.id, User.name, User.role, User.is_simulated, User.is_active)


def _auth_from_row(row, via: str, session_id: int | None = None, csrf: str | None = None) -> AuthUser:  # type: ignore[no-untyped-def]
    uid, name, role, simulated = row[:4]
    return AuthUser(id=uid, name=name, role=Role(role), is_simulated=simulated, via=via, session_id=session_id,
                    csrf_token=csrf)


_SESSION_LOOKUP = (
    select(*_USER_COLUMNS, AuthSession.id, AuthSession.revoked_at, AuthSession.expires_at)
    .join(User, User.id == AuthSession.user_id)
    .where(AuthSession.token_hash == bindparam("hash"))
)
_TOKEN_LOOKUP = (
    select(*_USER_COLUMNS, ApiToken.id, ApiToken.revoked_at, ApiToken.last_used_at)
    .join(User, User.id == ApiToken.user_id)
    .where(ApiToken.token_hash == bindparam("hash"))
)


def _session_key(raw: str) -> str:
    return "s:" + security.token_hash(raw)


def _token_key(raw: str) -> str:
    return "t:" + security.token_hash(raw)


def cached_session_user(db: Database, raw: str) -> AuthUser | None:
    """The user of a session cookie from this process's auth cache, without a query; None: ask user_for_session."""
    hit = db.auth_cache.get(_session_key(raw))
    if hit is None:
        return None
    user, expires_at = hit
    return user if expires_at > utcnow() else None


def cached_token_user(db: Database, raw: str) -> AuthUser | None:
    """The user of an API token from the auth cache; None: ask user_for_token (which also records its use)."""
    return db.auth_cache.get(_token_key(raw))


def user_for_session(db: Database, raw: str) -> AuthUser | None:
    """The user of a live session cookie (plain columns, no ORM objects: this runs on every request). A live
    one is kept in the auth cache (app.core.auth_cache) for the requests that follow."""
    cached = cached_session_user(db, raw)
    if cached is not None:
        return cached
    key, epoch, now = _session_key(raw), db.auth_cache.epoch(), utcnow()
    with db.read() as session:
        row = session.execute(_SESSION_LOOKUP, {"hash": key[2:]}).first()
    if row is None:
        return None
    active, session_id, revoked_at, expires_at = row[4:]
    if revoked_at is not None or expires_at <= now or not active:
        return None
    user = _auth_from_row(row, "session", session_id, security.csrf_for(raw))
    db.auth_cache.put(key, (user, expires_at), epoch)
    return user


def user_for_token(db: Database, raw: str) -> AuthUser | None:
    """The user of a live API token; records its use at most every TOKEN_TOUCH_S (the cache's TTL is shorter,
    so a token in use is looked up, and touched, again in time)."""
    cached = cached_token_user(db, raw)
    if cached is not None:
        return cached
    key, epoch, now = _token_key(raw), db.auth_cache.epoch(), utcnow()
    with db.read() as session:
        row = session.execute(_TOKEN_LOOKUP, {"hash": key[2:]}).first()
    if row is None:
        return None
    active, token_id, revoked_at, last_used_at = row[4:]
    if revoked_at is not None or not active:
        return None
    if last_used_at is None or (now - last_used_at).total_seconds() > TOKEN_TOUCH_S:

        def touch(session: Session) -> None:
            session.execute(update(ApiToken).where(ApiToken.id == token_id).values(last_used_at=now))

        db.run_write(touch)
    user = _auth_from_row(row, "token")
    db.auth_cache.put(key, user, epoch)
    return user


def logout(db: Database, session_id: int) -> None:
    def tx(session: Session) -> None:
        session.execute(
            update(AuthSession).where(AuthSession.id == session_id).values(revoked_at=utcnow())
        )

    db.run_write(tx)
    db.auth_cache.changed()


def change_password(
    db: Database, user_id: int, old_password: str, new_password: str, *, revoke_tokens: bool = False
) -> TokenCount:
    """The user's own change: every session of the user ends (the caller starts a new one). API tokens keep
    working unless `revoke_tokens`; the answer counts the revoked and the still active ones."""
    check_password(new_password)
    with db.read() as session:
        user = session.get(User, user_id)
    if user is None or not security.verify_password(old_password or "", user.password_hash):
        raise Invalid("old_password: wrong password")
    new_hash = security.hash_password(new_password)

    def tx(session: Session) -> TokenCount:
        row = session.get(User, user_id)
        row.password_hash = new_hash
        row.password_changed_at = utcnow()
        session.add(row)
        _revoke_sessions(session, user_id)
        revoked = _revoke_tokens(session, user_id) if revoke_tokens else 0
        return TokenCount(revoked=revoked, active=_active_tokens(session, user_id))

    counts = db.run_write(tx)
    db.auth_cache.changed()
    return counts


def token_counts(db: Database, user_id: int) -> int:
    """How many live API tokens the user has (the password page says what a change leaves working)."""
    with db.read() as session:
        return _active_tokens(session, user_id)


def start_session(db: Database, user_id: int, *, ip: str, user_agent: str = "", session_days: int = 14) -> tuple[str, AuthUser]:
    """A fresh session without a password check (after a password change)."""
    raw = security.new_token()

    def tx(session: Session) -> tuple[int, User]:
        user = session.get(User, user_id)
        row = AuthSession(
            token_hash=security.token_hash(raw),
            user_id=user_id,
            expires_at=utcnow() + dt.timedelta(days=session_days),
            ip=ip[:64],
            user_agent=(user_agent or "")[:255],
        )
        session.add(row)
        session.flush()
        return row.id, user

    session_id, user = db.run_write(tx)
    return raw, _auth_user(user, "session", session_id, security.csrf_for(raw))


# --- personal API tokens ---


def create_token(db: Database, user_id: int, name: str = "") -> tuple[str, ApiToken]:
    """A new token; the raw value is returned once and never stored."""
    raw = security.new_token(security.TOKEN_PREFIX)
    name = (name or "token")[:64]

    def tx(session: Session) -> ApiToken:
        if session.get(User, user_id) is None:
            raise NotFound(f"no user with id {user_id}")
        row = ApiToken(token_hash=security.token_hash(raw), prefix=raw[:10], name=name, user_id=user_id)
        session.add(row)
        session.flush()
        return row

    return raw, db.run_write(tx)


def list_tokens(db: Database, user_id: int | None = None) -> list[ApiToken]:
    with db.read() as session:
        stmt = select(ApiToken).order_by(ApiToken.id)
        if user_id is not None:
            stmt = stmt.where(ApiToken.user_id == user_id)
        return list(session.exec(stmt).all())


def revoke_token(db: Database, token_id: int, *, owner_id: int | None = None) -> None:
    """Revoke a token; with `owner_id`, only that user's own (someone else's is reported as unknown)."""

    def tx(session: Session) -> None:
        row = session.get(ApiToken, token_id)
        if row is None or (owner_id is not None and row.user_id != owner_id):
            raise NotFound(f"no token with id {token_id}")
        if row.revoked_at is None:
            row.revoked_at = utcnow()
            session.add(row)

    db.run_write(tx)
    db.auth_cache.changed()
