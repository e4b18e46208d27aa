"""Accounts (admins)."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, Field

from app.api.deps import AdminUser, DbDep, RowId
from app.core import security
from app.models import Role
from app.schemas.common import errors
from app.schemas.users import AccountPublic
from app.services import users as user_service

router = APIRouter(prefix="/api/users", tags=["users"], responses=errors(401, 403))


class NewUser(BaseModel):
    name: str = Field(max_length=64)
    role: str = Field(Role.annotator.value, max_length=16)
    password: str = Field(max_length=security.MAX_PASSWORD_LENGTH)


class UserPatch(BaseModel):
    role: str | None = Field(None, max_length=16)
    is_active: bool | None = Field(None, description="false ends the user's sessions and revokes their API tokens")
    password: str | None = Field(None, max_length=security.MAX_PASSWORD_LENGTH,
                                 description="a new password: ends the user's sessions")
    revoke_tokens: bool = Field(False, description="with a new password: also revoke the user's API tokens")


@router.get("", response_model=list[AccountPublic])
def list_users(_admin: AdminUser, db: DbDep) -> list[AccountPublic]:
    return [AccountPublic.of(u) for u in user_service.list_users(db)]


@router.post("", status_code=201, response_model=AccountPublic, responses=errors(409, 413, 422))
def create_user(body: NewUser, _admin: AdminUser, db: DbDep) -> AccountPublic:
    return AccountPublic.of(user_service.create_user(db, body.name, body.role, body.password))


@router.patch("/{user_id}", response_model=AccountPublic, responses=errors(404, 409, 413, 422))
def update_user(user_id: RowId, body: UserPatch, _admin: AdminUser, db: DbDep) -> AccountPublic:
    """Change a role, (de)activate, or set a new password (ends the user's sessions; `revoke_tokens` also revokes
    their API tokens). Deactivation ends the sessions and revokes the tokens."""
    user = user_service.update_user(
        db, user_id, role=body.role, is_active=body.is_active, password=body.password,
        revoke_tokens=body.revoke_tokens,
    )
    return AccountPublic.of(user)
