"""Personal API tokens: for scripts, sent as `Authorization: Bearer <token>`."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, Field

from app.api.deps import CurrentUser, DbDep, RowId
from app.models import Role
from app.schemas.common import Ok, errors
from app.schemas.users import NewTokenPublic, TokenPublic
from app.services import users as user_service

router = APIRouter(prefix="/api/tokens", tags=["tokens"], responses=errors(401))


class NewToken(BaseModel):
    name: str = Field("token", max_length=64, description="what the token is for")


@router.get("", response_model=list[TokenPublic])
def list_tokens(user: CurrentUser, db: DbDep) -> list[TokenPublic]:
    """Your tokens (admins: everyone's)."""
    owner = None if user.has_role(Role.admin) else user.id
    return [TokenPublic.of(t) for t in user_service.list_tokens(db, owner)]


@router.post("", status_code=201, response_model=NewTokenPublic, responses=errors(403, 413, 422))
def create_token(body: NewToken, user: CurrentUser, db: DbDep) -> NewTokenPublic:
    """A new token for yourself. `token` is shown only in this answer."""
    raw, row = user_service.create_token(db, user.id, body.name)
    return NewTokenPublic(**TokenPublic.of(row).model_dump(), token=raw)


@router.delete("/{token_id}", response_model=Ok, responses=errors(403, 404))
def revoke_token(token_id: RowId, user: CurrentUser, db: DbDep) -> Ok:
    owner = None if user.has_role(Role.admin) else user.id
    user_service.revoke_token(db, token_id, owner_id=owner)
    return Ok()
