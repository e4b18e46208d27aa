"""Page routes. The app factory includes `router`."""

from __future__ import annotations

from fastapi import APIRouter

router = APIRouter(include_in_schema=False)
