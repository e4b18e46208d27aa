"""The policy registry: SIP checkpoints a rollout or calibration job may name, by id only.

Two sources, one list (``list_policies``):

- ``<data dir>/policies/pol-<16 hex>/``: a complete checkpoint folder (config.json, model.safetensors,
  normalizer.json, loss.png) plus ``policy.json`` (this registry's record: id, name, where it came from, a sha256
  of every file). A ``policy-train`` job writes its checkpoint in its work folder and renames it here as its
  last step; the entry is listed only once its job is ``succeeded`` (a folder renamed in the moment before a
  cancel or a crash belongs to a job that did not succeed, so nothing lists it). ``dasip policy import PATH``
  copies a checkpoint folder here (listed at once, no job).
- ``<repo>/checkpoints/<name>/`` (committed checkpoints, read-only): listed as ``repo-<name>`` so a newcomer can
  pick them without importing anything. They have no ``policy.json``; nothing here writes into them.

No database table: the folder is the record, the job row decides visibility, and a request never carries a path.
The episode stores a policy-train job can learn from are listed here too (``training_stores``).
"""

from __future__ import annotations

import datetime as dt
import json
import re
import secrets
import shutil
import tempfile
from pathlib import Path
from typing import Any

from sqlmodel import col, select

from app.core.config import Settings
from app.core.db import Database
from app.core.files import move_folder, write_json_atomic
from app.models import Dataset, Job, JobStatus, Project
from app.services.errors import Conflict, Invalid, NotFound
from classifiers.artifact import sha256_file

POLICY_ID_RE = re.compile(r"^(pol-[0-9a-f]{16}|repo-[a-z0-9][a-z0-9_.-]{0,62})$")
ENTRY = "policy.json"
ENTRY_FORMAT = "dasip-policy-entry"
CHECKPOINT_FILES = ("config.json", "model.safetensors", "normalizer.json")
REPO_CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"


class PolicyDamaged(Conflict):
    """A registered checkpoint whose files are missing or changed (409; the message names the file)."""


def policies_dir(settings: Settings) -> Path:
    return settings.data_dir / "policies"


def new_policy_id() -> str:
    return f"pol-{secrets.token_hex(8)}"


def _files(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): sha256_file(p) for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != ENTRY and not p.name.startswith(".")}


def _config(folder: Path) -> dict[str, Any]:
    """config.json of a checkpoint folder as plain JSON (no torch needed to list policies)."""
    path = folder / "config.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise Invalid(f"{folder.name}: not a policy checkpoint (config.json: {exc})") from None
    if not isinstance(data, dict):
        raise Invalid(f"{folder.name}: config.json is not an object")
    return data


def _describe_config(cfg: dict[str, Any]) -> dict[str, Any]:
    keys = ("task", "obs_type", "interpolant", "target", "state_dim", "action_dim", "down_dims", "image_size",
            "horizon", "n_obs_steps", "n_action_steps")
    return {k: cfg.get(k) for k in keys}


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


# ------------------------------------------------------------------------------------------- writing


def publish_policy(settings: Settings, folder: Path, *, name: str, source: str, job_id: int | None = None,
                   extra: dict[str, Any] | None = None) -> str:
    """Record a finished checkpoint folder (its policy.json) and rename it into policies/<new id>; the new id."""
    for required in CHECKPOINT_FILES:
        if not (folder / required).is_file():
            raise Invalid(f"{folder.name}: not a policy checkpoint ({required} is missing)")
    policy_id = new_policy_id()
    entry = {"format": ENTRY_FORMAT, "format_version": 1, "id": policy_id, "name": name[:200], "source": source,
             "job_id": job_id, "created_at": _now(), "config": _describe_config(_config(folder)),
             "files": _files(folder), **(extra or {})}
    write_json_atomic(folder / ENTRY, entry)
    root = policies_dir(settings)
    root.mkdir(parents=True, exist_ok=True)
    dest = root / policy_id
    move_folder(folder, dest)
    return policy_id


def import_policy(settings: Settings, path: Path, name: str | None = None) -> str:
    """Copy a checkpoint folder into the registry (checked by loading it); returns its id."""
    from policy.modeling_sip import CheckpointError, SIPPolicy

    if not path.is_dir():
        raise Invalid(f"{path}: no such checkpoint folder")
    try:
        SIPPolicy.from_pretrained(path)
    except CheckpointError as exc:
        raise Invalid(str(exc)) from None
    root = policies_dir(settings)
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".import.tmp-", dir=root))
    try:
        staged = tmp / "ckpt"
        # train_state.pt is resume-only state (optimiser etc.): the registry keeps what a rollout loads
        shutil.copytree(path, staged, ignore=shutil.ignore_patterns("train_state.pt", ENTRY, ".*"))
        return publish_policy(settings, staged, name=name or path.resolve().name, source="import",
                              extra={"imported_from": path.resolve().name})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# ------------------------------------------------------------------------------------------- reading


def _repo_entries(repo_dir: Path) -> list[dict[str, Any]]:
    out = []
    if not repo_dir.is_dir():
        return out
    for folder in sorted(repo_dir.iterdir()):
        pid = f"repo-{folder.name.lower()}"
        if not folder.is_dir() or not POLICY_ID_RE.match(pid) or not (folder / "config.json").is_file():
            continue
        try:
            cfg = _config(folder)
        except Invalid:
            continue
        out.append({"id": pid, "name": folder.name, "source": "repo", "job_id": None, "read_only": True,
                    "created_at": None, "config": _describe_config(cfg)})
    return out


def _entries(settings: Settings) -> list[tuple[dict[str, Any], Path]]:
    root = policies_dir(settings)
    found = []
    if root.is_dir():
        for folder in root.iterdir():
            if not POLICY_ID_RE.match(folder.name) or not folder.is_dir():
                continue
            try:
                entry = json.loads((folder / ENTRY).read_text())
            except (OSError, json.JSONDecodeError):
                continue  # not ours or half-written: never listed
            if isinstance(entry, dict) and entry.get("id") == folder.name:
                found.append((entry, folder))
    return found


def _succeeded(db: Database, job_ids: set[int]) -> set[int]:
    if not job_ids:
        return set()
    with db.read() as session:
        rows = session.exec(select(Job.id).where(col(Job.id).in_(sorted(job_ids)),
                                                 Job.status == JobStatus.succeeded.value)).all()
    return {int(r) for r in rows}


def _public(entry: dict[str, Any]) -> dict[str, Any]:
    keys = ("id", "name", "source", "job_id", "created_at", "config", "read_only", "train")
    out = {k: entry.get(k) for k in keys}
    out["read_only"] = bool(entry.get("read_only", False))
    return out


def list_policies(db: Database, settings: Settings, *, repo_dir: Path | None = None) -> list[dict[str, Any]]:
    """Registered checkpoints newest first, then the repo's committed ones."""
    entries = _entries(settings)
    ok = _succeeded(db, {int(e["job_id"]) for e, _ in entries if e.get("job_id") is not None})
    mine = [_public(e) for e, _ in entries if e.get("job_id") is None or int(e["job_id"]) in ok]
    mine.sort(key=lambda e: e.get("created_at") or "", reverse=True)
    return mine + _repo_entries(repo_dir or REPO_CHECKPOINTS)


def _find(db: Database, settings: Settings, policy_id: str, repo_dir: Path | None) -> tuple[dict[str, Any], Path]:
    if not POLICY_ID_RE.match(policy_id or ""):
        raise NotFound(f"no policy checkpoint {policy_id!r}")
    if policy_id.startswith("repo-"):
        for entry in _repo_entries(repo_dir or REPO_CHECKPOINTS):
            if entry["id"] == policy_id:
                return entry, (repo_dir or REPO_CHECKPOINTS) / entry["name"]
        raise NotFound(f"no policy checkpoint {policy_id!r}")
    folder = policies_dir(settings) / policy_id
    try:
        entry = json.loads((folder / ENTRY).read_text())
    except (OSError, json.JSONDecodeError):
        raise NotFound(f"no policy checkpoint {policy_id!r}") from None
    job_id = entry.get("job_id")
    if job_id is not None and int(job_id) not in _succeeded(db, {int(job_id)}):
        raise NotFound(f"no policy checkpoint {policy_id!r}")
    return entry, folder


def get_policy(db: Database, settings: Settings, policy_id: str, *, repo_dir: Path | None = None) -> dict[str, Any]:
    entry, folder = _find(db, settings, policy_id, repo_dir)
    out = _public(entry)
    out["files"] = sorted(entry.get("files") or {})
    out["has_loss_png"] = (folder / "loss.png").is_file()
    try:
        out["config_full"] = _config(folder)
    except Invalid as exc:
        out["config_full"] = None
        out["error"] = str(exc)
    return out


def policy_folder(db: Database, settings: Settings, policy_id: str, *, verify: bool = True,
                  repo_dir: Path | None = None) -> Path:
    """The checkpoint folder of a listed policy; with ``verify`` every recorded file's sha256 is checked."""
    entry, folder = _find(db, settings, policy_id, repo_dir)
    if verify:
        for rel, digest in (entry.get("files") or {}).items():
            path = folder / rel
            if not path.is_file():
                raise PolicyDamaged(f"policy {policy_id}: {rel} is missing")
            if sha256_file(path) != digest:
                raise PolicyDamaged(f"policy {policy_id}: {rel} has changed since it was registered (sha256)")
    return folder


def loss_png(db: Database, settings: Settings, policy_id: str) -> Path:
    _, folder = _find(db, settings, policy_id, None)
    path = folder / "loss.png"
    if not path.is_file():
        raise NotFound(f"policy {policy_id} has no loss plot")
    return path


# ------------------------------------------------------------------------------------------- training data

# An episode store's folder name under the data dir's datasets/ (what a policy-train job names).
STORE_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,254}$")


def training_stores(db: Database, settings: Settings) -> list[dict[str, Any]]:
    """Episode stores under datasets/ that can train a policy (state + action), with their project if imported."""
    from policy.episodes import EpisodeFormatError, EpisodeStore  # zarr: loaded when the list is asked for

    with db.read() as session:
        owners = {d.store_dir: p for d, p in session.exec(
            select(Dataset, Project.name).join(Project, Project.id == Dataset.project_id)).all()}  # type: ignore[arg-type]
    out = []
    root = settings.datasets_dir
    if not root.is_dir():
        return out
    for folder in sorted(root.iterdir()):
        if not folder.is_dir() or not STORE_NAME_RE.match(folder.name):
            continue
        try:
            store = EpisodeStore.open(folder)
        except (EpisodeFormatError, OSError, ValueError):
            continue
        out.append({"name": folder.name, "project": owners.get(folder.name), "env": store.attrs.get("env"),
                    "episodes": store.n_episodes, "steps": store.n_steps,
                    "trainable": "state" in store.keys and "action" in store.keys})
    return out
