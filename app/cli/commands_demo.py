"""`dasip demo ...`: record scripted-expert episodes into the episode store."""

from __future__ import annotations

from app.cli.groups import demo  # noqa: F401
