"""Label snapshots: a project's consensus labels frozen, hashed and split, so trainers can name what they saw.

A snapshot holds every resolved frame of the project (label, how it was reached, soft label = vote distribution,
vote count, agreement, episode and step index, image hash) with an episode-level train/val/test split. Its
content hash is a sha256 over the rows sorted by (episode, index), using only things that are the same in every
copy of the data (episode names, image hashes, labels), not database ids. Creating a snapshot of unchanged labels
returns the existing one, so two models trained from "the same labels" share one snapshot id.

    from app.services.snapshots import create_snapshot, load_snapshot
    snap = create_snapshot("pusht-demo")            # SnapshotInfo
    data = load_snapshot(snap.id)                   # rows, classes, images (lazy), split indices
    x = data.images.as_array(); y = [data.class_index[r.label] for r in data.rows]
"""

from __future__ import annotations

import hashlib
import json
import uuid
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlmodel import Session, select

from app.core.config import Settings, get_settings
from app.core.db import Database, get_database
from app.models import Consensus, ConsensusStatus, Episode, Frame, Project, Snapshot, SnapshotRow, Vote
from app.services import images
from app.services.consensus import soft_labels
from app.services.errors import Invalid, NotFound
from app.services.labels import letters
from app.services.projects import get_project

SPLITS = ("train", "val", "test")
VAL_FRACTION = 0.1
TEST_FRACTION = 0.1


@dataclass(frozen=True)
class SnapshotInfo:
    id: str
    project: str
    content_hash: str
    classes: list[str]
    n_frames: int
    counts: dict[str, int]
    splits: dict[str, int]
    created_at: str
    env: str = ""  # the task of its episodes ("" when they are of several tasks or none is recorded)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Row:
    frame_id: int
    episode: str
    index: int
    image_hash: str
    image_ext: str
    label: str
    method: str
    soft: dict[str, float]
    n_votes: int
    agreement: float
    split: str
    phase: str | None = None

    def hashed(self) -> dict[str, Any]:
        """The fields the content hash covers (no DB ids)."""
        return {
            "episode": self.episode, "index": self.index, "image": self.image_hash, "label": self.label,
            "method": self.method, "soft": {k: round(v, 6) for k, v in sorted(self.soft.items())},
            "n_votes": self.n_votes, "split": self.split,
        }


class SnapshotImages(Sequence):
    """The snapshot's images, read from the frame store on demand (uint8 (H, W, 3))."""

    def __init__(self, frames_dir: Path, rows: list[Row]) -> None:
        self._dir = frames_dir
        self._rows = rows

    def __len__(self) -> int:
        return len(self._rows)

    def __getitem__(self, i):  # type: ignore[no-untyped-def, override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        row = self._rows[i]
        return images.load_image(self._dir, row.image_hash, row.image_ext)

    def __iter__(self) -> Iterator[np.ndarray]:
        for i in range(len(self)):
            yield self[i]

    def as_array(self) -> np.ndarray:
        """All images stacked (N, H, W, 3); they must share one size."""
        return np.stack(list(self)) if len(self) else np.zeros((0, 0, 0, 3), np.uint8)


@dataclass
class LoadedSnapshot:
    info: SnapshotInfo
    rows: list[Row]
    images: SnapshotImages
    class_index: dict[str, int] = field(default_factory=dict)

    def split_indices(self, split: str) -> list[int]:
        return [i for i, r in enumerate(self.rows) if r.split == split]

    def soft_matrix(self) -> np.ndarray:
        """(N, C) soft labels in `info.classes` order."""
        return np.array([[r.soft.get(c, 0.0) for c in self.info.classes] for r in self.rows], dtype=np.float32)


def assign_splits(project: str, episode_names: Sequence[str]) -> dict[str, str]:
    """Episode-level, deterministic: episodes ordered by sha256(project/episode); the first 10% (at least one when
    there are three or more episodes) go to test, the next 10% to val, the rest to train."""
    ordered = sorted(episode_names, key=lambda n: hashlib.sha256(f"{project}/{n}".encode()).hexdigest())
    n = len(ordered)
    n_test = max(1, round(n * TEST_FRACTION)) if n >= 3 else 0
    n_val = max(1, round(n * VAL_FRACTION)) if n >= 3 else 0
    out = {}
    for i, name in enumerate(ordered):
        out[name] = "test" if i < n_test else "val" if i < n_test + n_val else "train"
    return out


def content_hash(rows: Sequence[Row], classes: Sequence[str]) -> str:
    body = {"classes": list(classes), "rows": [r.hashed() for r in sorted(rows, key=lambda r: (r.episode, r.index))]}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def current_rows(session: Session, project: Project) -> list[Row]:
    """The project's resolved frames as snapshot rows (what a snapshot taken now would freeze)."""
    classes = letters(project)
    rows = session.exec(
        select(Frame, Consensus, Episode)
        .join(Consensus, Consensus.frame_id == Frame.id)
        .join(Episode, Episode.id == Frame.episode_id)
        .where(Frame.project_id == project.id, Consensus.status == ConsensusStatus.resolved.value)
        .order_by(Frame.seq)
    ).all()
    split = assign_splits(project.name, sorted({e.name for e in session.exec(
        select(Episode).where(Episode.project_id == project.id)).all()}))
    agree: dict[int, list[str]] = {}
    if rows:
        for fid, label in session.exec(
            select(Vote.frame_id, Vote.label).join(Frame, Frame.id == Vote.frame_id).where(Frame.project_id == project.id)
        ).all():
            agree.setdefault(fid, []).append(label)
    out = []
    for frame, cons, episode in rows:
        labels = agree.get(frame.id, [])
        out.append(
            Row(
                frame_id=frame.id, episode=episode.name, index=frame.index, image_hash=frame.image_hash,
                image_ext=frame.image_ext, label=cons.label, method=cons.method or "",
                soft=soft_labels(cons.counts, classes) or {c: float(c == cons.label) for c in classes},
                n_votes=len(labels),
                agreement=round(sum(1 for x in labels if x == cons.label) / len(labels), 6) if labels else 0.0,
                split=split[episode.name], phase=frame.phase,
            )
        )
    return out


def _info(session: Session, snap: Snapshot, project_name: str) -> SnapshotInfo:
    episodes = select(SnapshotRow.episode).where(SnapshotRow.snapshot_id == snap.id).distinct()
    envs = set(session.exec(select(Episode.env).where(
        Episode.project_id == snap.project_id, Episode.name.in_(episodes))).all())  # type: ignore[attr-defined]
    return SnapshotInfo(
        id=snap.id, project=project_name, content_hash=snap.content_hash, classes=list(snap.classes),
        n_frames=snap.n_frames, counts=dict(snap.counts), splits=dict(snap.splits), created_at=snap.created_at.isoformat(),
        env=envs.pop() if len(envs) == 1 else "",
    )


def create_snapshot(project: str, db: Database | None = None, *, created_by: int | None = None) -> SnapshotInfo:
    """Freeze the project's consensus labels now (or return the snapshot with the same content hash)."""
    db = db or get_database(get_settings())

    def tx(session: Session) -> SnapshotInfo:
        proj = get_project(session, project)
        rows = current_rows(session, proj)
        if not rows:
            raise Invalid(f"project {project!r} has no resolved frames yet: nothing to snapshot")
        classes = letters(proj)
        digest = content_hash(rows, classes)
        existing = session.exec(
            select(Snapshot).where(Snapshot.project_id == proj.id, Snapshot.content_hash == digest)
        ).first()
        if existing is not None:
            return _info(session, existing, proj.name)
        snap = Snapshot(
            id=f"snap-{uuid.uuid4().hex[:16]}", project_id=proj.id, content_hash=digest, classes=classes,
            n_frames=len(rows), counts=dict(Counter(r.label for r in rows)), splits=dict(Counter(r.split for r in rows)),
            created_by=created_by,
        )
        session.add(snap)
        session.flush()
        session.add_all(
            [
                SnapshotRow(snapshot_id=snap.id, frame_id=r.frame_id, episode=r.episode, index=r.index,
                            image_hash=r.image_hash, image_ext=r.image_ext, label=r.label, method=r.method,
                            soft=r.soft, n_votes=r.n_votes, agreement=r.agreement, split=r.split, phase=r.phase)
                for r in rows
            ]
        )
        return _info(session, snap, proj.name)

    return db.run_write(tx)


def get_snapshot(snapshot_id: str, db: Database | None = None) -> SnapshotInfo:
    db = db or get_database(get_settings())
    with db.read() as session:
        snap = session.get(Snapshot, snapshot_id) if snapshot_id.startswith("snap-") else None
        if snap is None:
            raise NotFound(f"no snapshot {snapshot_id!r}")
        project = session.get(Project, snap.project_id)
        return _info(session, snap, project.name)


def load_snapshot(
    snapshot_id: str, db: Database | None = None, settings: Settings | None = None
) -> LoadedSnapshot:
    """A snapshot's rows (sorted by episode, index) and its images, for trainers."""
    settings = settings or get_settings()
    db = db or get_database(settings)
    info = get_snapshot(snapshot_id, db)
    with db.read() as session:
        stored = session.exec(select(SnapshotRow).where(SnapshotRow.snapshot_id == snapshot_id)).all()
    rows = sorted(
        (
            Row(frame_id=r.frame_id, episode=r.episode, index=r.index, image_hash=r.image_hash, image_ext=r.image_ext,
                label=r.label, method=r.method, soft=dict(r.soft), n_votes=r.n_votes, agreement=r.agreement,
                split=r.split, phase=r.phase)
            for r in stored
        ),
        key=lambda r: (r.episode, r.index),
    )
    return LoadedSnapshot(
        info=info, rows=rows, images=SnapshotImages(settings.frames_dir, rows),
        class_index={c: i for i, c in enumerate(info.classes)},
    )


def list_snapshots(project: str, db: Database | None = None) -> list[SnapshotInfo]:
    db = db or get_database(get_settings())
    with db.read() as session:
        proj = get_project(session, project)
        snaps = session.exec(
            select(Snapshot).where(Snapshot.project_id == proj.id).order_by(Snapshot.created_at.desc())
        ).all()
        return [_info(session, s, proj.name) for s in snaps]
