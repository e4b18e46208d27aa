"""Accounts, the caller's own account, login answers and API tokens.

A user is serialised one way: `UserPublic` (who: id, name, role, simulated). The admin's list adds the account's
state (`AccountPublic`), the caller's own account adds how they are logged in (`MePublic`).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from app.models import ApiToken, Role, User
from app.schemas.common import Public, Timestamp
from app.services.users import AuthUser


class UserPublic(Public):
    id: int
    name: str
    role: Role
    simulated: bool = Field(description="a simulated annotator (app/services/simulate.py), not a person")

    @classmethod
    def of(cls, user: User | AuthUser) -> UserPublic:
        return cls(id=user.id, name=user.name, role=user.role, simulated=user.is_simulated)


class AccountPublic(UserPublic):
    """A user as the admins' account list shows it."""

    is_active: bool
    created_at: Timestamp

    @classmethod
    def of(cls, user: User) -> AccountPublic:  # type: ignore[override]
        return cls(**UserPublic.of(user).model_dump(), is_active=user.is_active,
                   created_at=user.created_at.isoformat())


class MePublic(UserPublic):
    """The caller's own account and how this request was authenticated."""

    via: Literal["session", "token"]
    csrf_token: str | None = Field(description="send back as X-CSRF-Token on writes (session logins only)")

    @classmethod
    def of(cls, user: AuthUser) -> MePublic:  # type: ignore[override]
        return cls(**UserPublic.of(user).model_dump(), via=user.via, csrf_token=user.csrf_token)


class LoginPublic(Public):
    csrf_token: str = Field(description="send back as X-CSRF-Token on writes")
    user: UserPublic


class PasswordChanged(Public):
    ok: bool = True
    csrf_token: str | None = Field(description="the fresh session's CSRF token (null for a token login)")
    tokens_revoked: int
    tokens_active: int


class TokenPublic(Public):
    id: int
    name: str
    prefix: str = Field(description="the token's first characters, to tell tokens apart")
    user_id: int
    created_at: Timestamp
    last_used_at: Timestamp | None
    revoked: bool

    @classmethod
    def of(cls, token: ApiToken) -> TokenPublic:
        return cls(id=token.id, name=token.name, prefix=token.prefix, user_id=token.user_id,
                   created_at=token.created_at.isoformat(),
                   last_used_at=token.last_used_at.isoformat() if token.last_used_at else None,
                   revoked=token.revoked_at is not None)


class NewTokenPublic(TokenPublic):
    token: str = Field(description="the secret: shown only in this answer")
