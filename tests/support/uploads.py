"""Zip files to upload and what the data dir and the database hold, to check that a refused upload left nothing."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path


def zip_members(members: dict[str, bytes]) -> bytes:
    """A zip of the given members (names may be hostile: that is what the tests send)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def zip_folder(folder: Path) -> bytes:
    """A zip of `folder` with the folder's own name as the top-level entry."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, (Path(folder.name) / p.relative_to(folder)).as_posix())
    return buf.getvalue()


def stored_state(db, settings) -> tuple:  # type: ignore[no-untyped-def]
    """(dataset, episode, frame row counts), (files under uploads/, datasets/, frames/ of the data dir)."""
    from sqlalchemy import func
    from sqlmodel import select

    from app.models import Dataset, Episode, Frame

    with db.read() as s:
        rows = tuple(s.exec(select(func.count()).select_from(t)).one() for t in (Dataset, Episode, Frame))
    files = tuple(
        sorted(str(p.relative_to(settings.data_dir)) for p in (settings.data_dir / d).rglob("*") if p.is_file())
        for d in ("uploads", "datasets", "frames")
    )
    return rows, files
