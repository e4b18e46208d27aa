"""Accounts: users, server-side sessions, personal API tokens, failed logins."""

from __future__ import annotations

import datetime as dt
from enum import StrEnum

from sqlalchemy import Index
from sqlmodel import Field, SQLModel

from app.models.base import utcnow


class Role(StrEnum):
    annotator = "annotator"
    researcher = "researcher"
    admin = "admin"


# Each role has the rights of the roles below it.
ROLE_RANK = {Role.annotator: 0, Role.researcher: 1, Role.admin: 2}


class User(SQLModel, table=True):
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(max_length=64, unique=True, index=True)
    role: str = Field(max_length=16, default=Role.annotator.value)
    # None for simulated users: they can never log in.
    password_hash: str | None = Field(default=None, max_length=255)
    is_active: bool = True
    is_simulated: bool = False
    created_at: dt.datetime = Field(default_factory=utcnow)
    password_changed_at: dt.datetime = Field(default_factory=utcnow)


class AuthSession(SQLModel, table=True):
    """A login session; the cookie holds the raw token, the DB only its sha256."""

    __tablename__ = "auth_session"
    id: int | None = Field(default=None, primary_key=True)
    token_hash: str = Field(max_length=64, unique=True)
    user_id: int = Field(foreign_key="user.id", index=True, ondelete="CASCADE")
    created_at: dt.datetime = Field(default_factory=utcnow)
    expires_at: dt.datetime
    revoked_at: dt.datetime | None = None
    ip: str | None = Field(default=None, max_length=64)
    user_agent: str | None = Field(default=None, max_length=255)


class ApiToken(SQLModel, table=True):
    """A personal API token for scripts (Authorization: Bearer); only its sha256 is stored."""

    __tablename__ = "api_token"
    id: int | None = Field(default=None, primary_key=True)
    token_hash: str = Field(max_length=64, unique=True)
    prefix: str = Field(max_length=16)  # first characters, so a user can tell tokens apart
    name: str = Field(max_length=64)
    user_id: int = Field(foreign_key="user.id", index=True, ondelete="CASCADE")
    created_at: dt.datetime = Field(default_factory=utcnow)
    last_used_at: dt.datetime | None = None
    revoked_at: dt.datetime | None = None


class LoginFailure(SQLModel, table=True):
    """One login attempt that has not succeeded, counted per (account, IP) for throttling. It is written before
    the password is checked and removed, with the pair's others, when a login succeeds."""

    __tablename__ = "login_failure"
    __table_args__ = (Index("ix_login_failure_who", "username", "ip", "at"),)
    id: int | None = Field(default=None, primary_key=True)
    username: str = Field(max_length=64)
    ip: str = Field(max_length=64)
    at: dt.datetime = Field(default_factory=utcnow)
