"""The artifact registry: publish a job's artifact folders, list and compare them, zip and export them.

A job's artifact is written inside the job's work folder; when the job succeeds the folder is verified
(classifiers.artifact.read_manifest checks every file's sha256), moved to ``artifacts/<id>`` under the data dir
and its row inserted in the transaction that marks the job succeeded. Requests name artifacts by id only.
"""

from __future__ import annotations

import re
import secrets
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlmodel import col, select

from app.core.config import Settings
from app.core.db import Database
from app.core.files import copy_folder, move_folder
from app.models import Artifact, Job, Project
from app.services.errors import Conflict, Invalid, NotFound
from classifiers.artifact import ArtifactError, read_manifest, sha256_file, zip_artifact

ARTIFACT_ID_RE = re.compile(r"^art-[0-9a-f]{16}$")


class ArtifactDamaged(Conflict):
    """The artifact's folder is missing or fails its manifest check (409, the message says which file)."""


@dataclass
class PendingArtifact:
    """An artifact folder a job handed in (inside its work dir): published when the job succeeds."""

    folder: Path
    name: str = ""
    project_id: int | None = None


def new_artifact_id() -> str:
    return f"art-{secrets.token_hex(8)}"


def _num(v: Any) -> Any:
    return round(float(v), 6) if isinstance(v, int | float) and not isinstance(v, bool) else None


def summarize_metrics(metrics: dict[str, Any]) -> dict[str, Any]:
    """The numbers the registry compares side by side, from any kind's manifest metrics."""
    split = metrics.get("held_out_split") or "test"
    scores = metrics.get(split) or {}
    latency = metrics.get("latency") or {}
    baseline = metrics.get("baseline") or {}
    training = metrics.get("training") or {}
    out: dict[str, Any] = {
        "split": split,
        "n": scores.get("n"),
        "accuracy": _num(scores.get("accuracy")),
        "macro_f1": _num(scores.get("macro_f1")),
        "baseline_accuracy": _num(baseline.get("accuracy")),
        "baseline_label": baseline.get("label"),
        "latency_median_ms": _num(latency.get("median_ms")),
        "latency_p95_ms": _num(latency.get("p95_ms")),
        "train_seconds": _num(training.get("seconds")),
        "epochs_run": training.get("epochs_run"),
    }
    if "val" in metrics and isinstance(metrics["val"], dict):
        out["val_accuracy"] = _num(metrics["val"].get("accuracy"))
    if "train_accuracy" in metrics:
        out["train_accuracy"] = _num(metrics["train_accuracy"])
    if isinstance(metrics.get("data_efficiency"), dict):
        out["data_efficiency"] = [{"train_images": r.get("train_images"), "accuracy": r.get("accuracy")}
                                  for r in metrics["data_efficiency"].get("rows", [])]
    if isinstance(metrics.get("noise_robustness"), dict):
        out["noise_robustness"] = [{"sigma": r.get("sigma"), "accuracy": r.get("accuracy")}
                                   for r in metrics["noise_robustness"].get("rows", [])]
    if isinstance(metrics.get("shots_study"), list):
        out["shots_study"] = [{"shots": r.get("shots"), "accuracy": r.get("accuracy")} for r in metrics["shots_study"]]
    if isinstance(metrics.get("committee"), dict) and isinstance(metrics["committee"].get("members"), int):
        out["committee"] = metrics["committee"]["members"]
    return out


def _size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def _new_row(settings: Settings, art_id: str, manifest: Any, dest: Path, name: str, project_id: int | None,
         snapshot_id: str | None, created_by: int | None = None) -> Artifact:
    """The registry row of the artifact folder `dest` (artifacts/<art_id>) from its manifest."""
    return Artifact(
        id=art_id, kind=manifest.kind, name=name, path=f"{settings.artifacts_dir.name}/{art_id}",
        project_id=project_id, snapshot_id=snapshot_id, snapshot_hash=(manifest.snapshot or {}).get("hash"),
        env=manifest.env, classes=list(manifest.classes), metrics=summarize_metrics(manifest.metrics),
        mapping_version=manifest.mapping_version, size_bytes=_size(dest), created_by=created_by,
    )


def stage(settings: Settings, pending: Sequence[PendingArtifact], job_id: int) -> list[tuple[Artifact, Path]]:
    """Verify each pending folder, move it to artifacts/<new id> and build its row (not inserted yet)."""
    settings.artifacts_dir.mkdir(parents=True, exist_ok=True)
    staged: list[tuple[Artifact, Path]] = []
    try:
        for p in pending:
            manifest = read_manifest(p.folder)
            art_id = new_artifact_id()
            dest = settings.artifacts_dir / art_id
            move_folder(p.folder, dest)
            snap_id = (manifest.snapshot or {}).get("id")
            name = p.name or f"{manifest.kind} · {snap_id or 'no snapshot'} · job {job_id}"
            staged.append((_new_row(settings, art_id, manifest, dest, name, p.project_id, snap_id), dest))
    except BaseException:
        unstage(staged)
        raise
    return staged


def unstage(staged: Sequence[tuple[Artifact, Path]]) -> None:
    """Remove published folders whose rows were never committed (the job did not end as succeeded)."""
    for _row, dest in staged:
        shutil.rmtree(dest, ignore_errors=True)


def import_artifact(db: Database, settings: Settings, src: Path, *, name: str | None = None,
                    project_id: int | None = None, user_id: int | None = None) -> dict[str, Any]:
    """Register an artifact folder made elsewhere (e.g. the repo's checkpoints/pusht_cnn): verified, copied to
    artifacts/<new id> under a temporary name, renamed, and its row inserted; a failed insert removes the copy."""
    src = Path(src)
    if not src.is_dir():
        raise Invalid(f"{src}: not a folder (an artifact is a folder with manifest.json)")
    try:
        manifest = read_manifest(src)
    except ArtifactError as exc:
        raise Invalid(str(exc)) from None
    settings.artifacts_dir.mkdir(parents=True, exist_ok=True)
    art_id = new_artifact_id()
    dest = settings.artifacts_dir / art_id
    copy_folder(src, dest)
    snap_id = (manifest.snapshot or {}).get("id")
    # a snapshot of another studio (or a benchmark's labels) is not one of ours: the manifest keeps it, the row not
    snap_id = snap_id if str(snap_id or "").startswith("snap-") and len(str(snap_id)) <= 32 else None
    row = _new_row(settings, art_id, manifest, dest, name or f"{manifest.kind} · imported from {src.name}", project_id,
               snap_id, created_by=user_id)
    try:
        with db.write() as session:
            session.add(row)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise
    return artifact_dict(row)


# ------------------------------------------------------------------------------------------- reading


def beats_baseline(metrics: dict[str, Any] | None) -> bool | None:
    """Whether the held-out accuracy is above always answering the training split's majority label (None when
    either number is missing). A classifier that does not beat it carries no information about the frame, so the
    pages flag it and the Rollouts page never ticks it for the user."""
    m = metrics or {}
    acc, base = m.get("accuracy"), m.get("baseline_accuracy")
    if not isinstance(acc, int | float) or not isinstance(base, int | float):
        return None
    return bool(acc > base)


def artifact_dict(a: Artifact, project: str | None = None) -> dict[str, Any]:
    return {
        "id": a.id, "kind": a.kind, "name": a.name, "project": project, "snapshot_id": a.snapshot_id,
        "snapshot_hash": a.snapshot_hash, "env": a.env, "classes": a.classes, "metrics": a.metrics,
        "beats_baseline": beats_baseline(a.metrics),
        "mapping_version": a.mapping_version, "size_bytes": a.size_bytes, "job_id": a.job_id,
        "created_at": a.created_at.isoformat() if a.created_at else None,
    }


def list_artifacts(db: Database, *, project: str | None = None, snapshot: str | None = None,
                   kind: str | None = None, limit: int = 200) -> list[dict[str, Any]]:
    """Newest first."""
    with db.read() as session:
        q = select(Artifact, Project.name).join(Project, col(Project.id) == col(Artifact.project_id), isouter=True)
        if project:
            q = q.where(Project.name == project)
        if snapshot:
            q = q.where(Artifact.snapshot_id == snapshot)
        if kind:
            q = q.where(Artifact.kind == kind)
        rows = session.exec(q.order_by(col(Artifact.created_at).desc()).limit(max(1, min(limit, 1000)))).all()
    return [artifact_dict(a, name) for a, name in rows]


def _row(db: Database, artifact_id: str) -> tuple[Artifact, str | None]:
    if not ARTIFACT_ID_RE.match(artifact_id or ""):
        raise NotFound(f"no artifact {artifact_id!r}")
    with db.read() as session:
        found = session.exec(
            select(Artifact, Project.name).join(Project, col(Project.id) == col(Artifact.project_id), isouter=True)
            .where(Artifact.id == artifact_id)
        ).first()
    if found is None:
        raise NotFound(f"no artifact {artifact_id!r}")
    return found[0], found[1]


def artifact_folder(db: Database, settings: Settings, artifact_id: str) -> Path:
    """The artifact's folder under the data dir (its row must exist; the path never comes from a request)."""
    row, _ = _row(db, artifact_id)
    folder = (settings.data_dir / row.path).resolve()
    root = settings.artifacts_dir.resolve()
    if root not in folder.parents:
        raise ArtifactDamaged(f"artifact {artifact_id}: its stored path {row.path!r} is outside the artifacts folder")
    return folder


def get_artifact(db: Database, settings: Settings, artifact_id: str) -> dict[str, Any]:
    """The row plus the manifest's full metrics, mapping, preprocessing and params (files are verified)."""
    row, project = _row(db, artifact_id)
    out = artifact_dict(row, project)
    folder = artifact_folder(db, settings, artifact_id)
    try:
        manifest = read_manifest(folder)
    except ArtifactError as exc:
        out.update({"damaged": True, "error": _message(exc, folder, artifact_id)})
        return out
    with db.read() as session:
        job = session.get(Job, row.job_id) if row.job_id is not None else None
    out.update({
        "damaged": False, "format_version": manifest.format_version, "mapping": manifest.mapping,
        "mapping_version": manifest.mapping_version, "preprocessing": manifest.preprocessing,
        "metrics_full": manifest.metrics, "params": manifest.params, "snapshot": manifest.snapshot,
        "code_version": manifest.code_version, "manifest_created_at": manifest.created_at,
        "files": sorted(manifest.files), "has_confusion_png": "confusion_matrix.png" in manifest.files,
        "job": None if job is None else {"id": job.id, "kind": job.kind, "status": job.status},
    })
    return out


def _message(exc: Exception, folder: Path, artifact_id: str) -> str:
    # The manifest check names the folder by its absolute path; people know the artifact by its id.
    return str(exc).replace(str(folder), f"artifact {artifact_id}")


def confusion_png(db: Database, settings: Settings, artifact_id: str) -> Path:
    folder = artifact_folder(db, settings, artifact_id)
    try:
        manifest = read_manifest(folder, verify=False)
    except ArtifactError as exc:
        raise ArtifactDamaged(_message(exc, folder, artifact_id)) from None
    digest = manifest.files.get("confusion_matrix.png")
    path = folder / "confusion_matrix.png"
    if digest is None:
        raise NotFound(f"artifact {artifact_id} has no confusion matrix plot")
    if not path.is_file() or sha256_file(path) != digest:
        raise ArtifactDamaged(f"artifact {artifact_id}: confusion_matrix.png is missing or damaged")
    return path


def zip_to(db: Database, settings: Settings, artifact_id: str, out: Path) -> Path:
    """The artifact as a zip at ``out`` (verified first; atomic)."""
    folder = artifact_folder(db, settings, artifact_id)
    try:
        return zip_artifact(folder, out)
    except ArtifactError as exc:
        raise ArtifactDamaged(_message(exc, folder, artifact_id)) from None


def export_artifact(db: Database, settings: Settings, artifact_id: str, out: Path, fmt: str = "auto") -> Path:
    """Copy an artifact out of the registry: ``fmt`` zip, folder, or auto (zip when ``out`` ends in .zip)."""
    if fmt not in ("auto", "zip", "folder"):
        raise Invalid(f"format: {fmt!r} is not zip, folder or auto")
    as_zip = fmt == "zip" or (fmt == "auto" and out.suffix.lower() == ".zip")
    if out.exists():
        raise Conflict(f"{out}: already exists (choose a new path)")
    if as_zip:
        return zip_to(db, settings, artifact_id, out)
    folder = artifact_folder(db, settings, artifact_id)
    try:
        read_manifest(folder)
    except ArtifactError as exc:
        raise ArtifactDamaged(_message(exc, folder, artifact_id)) from None
    out.parent.mkdir(parents=True, exist_ok=True)
    copy_folder(folder, out)
    return out
