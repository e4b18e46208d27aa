"""Label exports: jsonl, csv, parquet, imagefolder. Every export is a snapshot's rows (see snapshots.py).

Each row: snapshot id + content hash, frame id, episode and step index, the episode-level split, consensus
label and method, soft labels (one `soft_<letter>` column each), vote count, agreement (share of the frame's votes
equal to the consensus), the votes (who, what, simulated or not), the image's hash and file name, the oracle phase
(None when the source had none). imagefolder: <split>/<label>/<episode>_<index>.<ext> plus metadata.jsonl
(Hugging Face's imagefolder layout), as a folder, or a zip when the output name ends in .zip.
Files are written under a temporary name in the target folder and renamed when complete.
"""

from __future__ import annotations

import csv
import json
import re
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlmodel import select

from app.core.config import Settings
from app.core.db import Database
from app.core.files import atomic_path, temp_beside
from app.models import Frame, User, Vote
from app.services import images
from app.services.errors import Invalid
from app.services.projects import get_project, project_counts
from app.services.snapshots import SnapshotInfo, create_snapshot, load_snapshot
from app.services.stuck import left_out

FORMATS = ("jsonl", "csv", "parquet", "imagefolder")
MEDIA_TYPES = {
    "jsonl": "application/x-ndjson",
    "csv": "text/csv",
    "parquet": "application/vnd.apache.parquet",
    "imagefolder": "application/zip",
}


@dataclass(frozen=True)
class ExportResult:
    snapshot: SnapshotInfo
    path: Path
    rows: int
    format: str
    left_out: dict[str, int]  # frames without a consensus label: {total, waiting, stuck, review}


def check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise Invalid(f"format: {fmt!r} is not one of {', '.join(FORMATS)}")
    return fmt


def export_rows(db: Database, settings: Settings, project: str, created_by: int | None = None) -> tuple[SnapshotInfo, list[dict[str, Any]]]:
    snap = create_snapshot(project, db, created_by=created_by)
    data = load_snapshot(snap.id, db, settings)
    ids = [r.frame_id for r in data.rows]
    votes: dict[int, list[dict[str, Any]]] = {}
    with db.read() as session:
        for chunk in range(0, len(ids), 5000):
            part = ids[chunk : chunk + 5000]
            for fid, label, mode, name, simulated in session.exec(
                select(Vote.frame_id, Vote.label, Vote.mode, User.name, User.is_simulated)
                .join(User, User.id == Vote.user_id)
                .join(Frame, Frame.id == Vote.frame_id)
                .where(Vote.frame_id.in_(part))
                .order_by(Vote.frame_id, Vote.slot)
            ).all():
                votes.setdefault(fid, []).append({"user": name, "label": label, "mode": mode, "simulated": simulated})
    out = []
    for r in data.rows:
        row: dict[str, Any] = {
            "snapshot_id": snap.id,
            "snapshot_hash": snap.content_hash,
            "project": snap.project,
            "frame_id": r.frame_id,
            "episode": r.episode,
            "index": r.index,
            "split": r.split,
            "label": r.label,
            "method": r.method,
            "n_votes": r.n_votes,
            "agreement": r.agreement,
        }
        for letter in snap.classes:
            row[f"soft_{letter}"] = float(r.soft.get(letter, 0.0))
        row["votes"] = votes.get(r.frame_id, [])
        row["image_hash"] = r.image_hash
        row["image"] = f"{r.image_hash}.{r.image_ext}"
        row["oracle_phase"] = r.phase
        out.append(row)
    return snap, out


def _write_table(rows: list[dict[str, Any]], fmt: str, path: Path) -> None:
    if fmt == "jsonl":
        with open(path, "w", encoding="utf-8") as f:
            for row in rows:
                f.write(json.dumps(row, separators=(",", ":")) + "\n")
    elif fmt == "csv":
        fields = list(rows[0]) if rows else ["snapshot_id"]
        with open(path, "w", encoding="utf-8", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields)
            writer.writeheader()
            for row in rows:
                writer.writerow({**row, "votes": json.dumps(row["votes"], separators=(",", ":"))})
    elif fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        vote_type = pa.list_(
            pa.struct([("user", pa.string()), ("label", pa.string()), ("mode", pa.string()), ("simulated", pa.bool_())])
        )
        columns = list(rows[0]) if rows else []
        arrays = {}
        for name in columns:
            values = [row[name] for row in rows]
            arrays[name] = pa.array(values, type=vote_type) if name == "votes" else pa.array(values)
        table = pa.table(arrays) if arrays else pa.table({"snapshot_id": pa.array([], pa.string())})
        pq.write_table(table, path)


def _safe_part(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("._") or "x"


def _write_imagefolder(rows: list[dict[str, Any]], settings: Settings, folder: Path) -> None:
    folder.mkdir(parents=True)
    with open(folder / "metadata.jsonl", "w", encoding="utf-8") as meta:
        for row in rows:
            ext = row["image"].rsplit(".", 1)[1]
            rel = Path(row["split"]) / row["label"] / f"{_safe_part(row['episode'])}_{row['index']:05d}.{ext}"
            (folder / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(images.image_path(settings.frames_dir, row["image_hash"], ext), folder / rel)
            meta.write(json.dumps({"file_name": rel.as_posix(), **row}, separators=(",", ":")) + "\n")


def write_export(rows: list[dict[str, Any]], fmt: str, out: Path, settings: Settings) -> Path:
    """Write rows to `out` atomically. imagefolder: a folder, or a zip when `out` ends in .zip."""
    check_format(fmt)
    out = Path(out)
    if fmt != "imagefolder":
        with atomic_path(out) as tmp:
            _write_table(rows, fmt, tmp)
        return out
    if out.suffix.lower() != ".zip":
        if out.exists():
            raise Invalid(f"--out: {out} exists already (an imagefolder export makes a new folder)")
        with atomic_path(out) as folder:  # _write_imagefolder makes the folder
            _write_imagefolder(rows, settings, folder)
        return out
    folder = temp_beside(out, "dir")  # staged here, then zipped; only the zip is kept
    try:
        _write_imagefolder(rows, settings, folder)
        with atomic_path(out) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as zf:
            for path in sorted(folder.rglob("*")):
                if path.is_file():
                    zf.write(path, path.relative_to(folder).as_posix())
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return out


def export_labels(
    db: Database, settings: Settings, project: str, fmt: str, out: Path, *, created_by: int | None = None
) -> ExportResult:
    check_format(fmt)
    snap, rows = export_rows(db, settings, project, created_by)
    path = write_export(rows, fmt, out, settings)
    with db.read() as session:
        proj = get_project(session, project)
        missing = left_out(session, proj, project_counts(session, proj))
    return ExportResult(snapshot=snap, path=path, rows=len(rows), format=fmt, left_out=missing)


def describe_left_out(missing: dict[str, int]) -> str:
    """For people: "3 frames left out: 1 waiting for votes, 1 stuck, 1 in review" (or "no frame left out")."""
    if not missing.get("total"):
        return "no frame left out"
    parts = [f"{missing[key]} {what}" for key, what in
             (("waiting", "waiting for votes"), ("stuck", "stuck (cannot get k votes)"), ("review", "in review"))
             if missing.get(key)]
    return f"{missing['total']} frame{'s' if missing['total'] != 1 else ''} left out: {', '.join(parts)}"
