"""Accounts (admins)."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel

from app.api.deps import AdminUser, DbDep, RowId
from app.models import Role
from app.services import users as user_service

router = APIRouter(prefix="/api/users", tags=["users"])


class NewUser(BaseModel):
    name: str
    role: str = Role.annotator.value
    password: str


class UserPatch(BaseModel):
    role: str | None = None
    is_active: bool | None = None
    password: str | None = None


@router.get("")
def list_users(_admin: AdminUser, db: DbDep) -> list[dict]:
    return [user_service.user_dict(u) for u in user_service.list_users(db)]


@router.post("", status_code=201)
def create_user(body: NewUser, _admin: AdminUser, db: DbDep) -> dict:
    return user_service.user_dict(user_service.create_user(db, body.name, body.role, body.password))


@router.patch("/{user_id}")
def update_user(user_id: RowId, body: UserPatch, _admin: AdminUser, db: DbDep) -> dict:
    """Change a role, (de)activate, or set a new password (ends the user's sessions)."""
    user = user_service.update_user(
        db, user_id, role=body.role, is_active=body.is_active, password=body.password
    )
    return user_service.user_dict(user)
