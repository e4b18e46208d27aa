"""Classifier artifacts: the contract between classifier training and the policy runtime.

An artifact is a folder::

    ARTIFACT/
      manifest.json        # what this module reads and writes
      model.safetensors    # weights (or adapter/, exemplars/ ... per kind)

``manifest.json`` holds the format version, the kind (cnn, resnet18, fewshot-vlm, lora-vlm), the task
(env) whose frames it learned from, the classes in output order, preprocessing, metrics, the label snapshot
it learned from, created-at, code version, the triple mapping (label -> "steps:solver:mode:last", plain
data that ``policy`` parses) and a sha256 for every file so a damaged artifact is caught before it is used.

Every kind registers a loader here; ``load_artifact(path)`` returns an object with
``classes`` and ``predict(images) -> probabilities``.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from classifiers.atomic import atomic_path, write_text_atomic

FORMAT = "dasip-classifier"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"


class ArtifactError(Exception):
    """A missing, damaged or foreign artifact. The message names the folder and the problem."""


@runtime_checkable
class Classifier(Protocol):
    """What every artifact kind loads into. ``policy`` has its own structural twin of this."""

    classes: list[str]

    def predict(self, images: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        """RGB uint8 images (B, H, W, 3) or a list of (H, W, 3) -> (B, len(classes)) probabilities."""
        ...


@dataclass
class Manifest:
    kind: str
    classes: list[str]
    mapping: dict[str, str]
    preprocessing: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    snapshot: dict[str, Any] = field(default_factory=dict)  # {"id": ..., "hash": ...}
    params: dict[str, Any] = field(default_factory=dict)  # training parameters / model reference
    created_at: str = ""
    code_version: str = ""
    mapping_version: int = 1
    files: dict[str, str] = field(default_factory=dict)  # relative path -> sha256
    # the task whose frames it learned from (pusht, lift, ...; "" unknown): the runtime refuses another task's
    # rollouts, since a classifier of Push-T frames answers something on Lift frames, just nothing meaningful
    env: str = ""
    format: str = FORMAT
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        if not self.env:  # the trainers pass the snapshot reference, which knows its episodes' task
            self.env = str(self.snapshot.get("env") or "")

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": self.format,
            "format_version": self.format_version,
            "kind": self.kind,
            "env": self.env,
            "classes": list(self.classes),
            "mapping": dict(self.mapping),
            "mapping_version": self.mapping_version,
            "preprocessing": self.preprocessing,
            "metrics": self.metrics,
            "snapshot": self.snapshot,
            "params": self.params,
            "created_at": self.created_at,
            "code_version": self.code_version,
            "files": dict(sorted(self.files.items())),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "manifest") -> Manifest:
        if not isinstance(data, Mapping):
            raise ArtifactError(f"{where}: manifest is not a JSON object")
        if data.get("format") != FORMAT:
            raise ArtifactError(f"{where}: not a DASIP classifier artifact (format={data.get('format')!r})")
        version = data.get("format_version")
        if not isinstance(version, int) or version > FORMAT_VERSION:
            raise ArtifactError(
                f"{where}: format_version {version!r} is not supported (this code reads <= {FORMAT_VERSION})"
            )
        for key in ("kind", "classes", "mapping"):
            if key not in data:
                raise ArtifactError(f"{where}: manifest has no {key!r}")
        classes = data["classes"]
        if not isinstance(classes, list) or not classes or not all(isinstance(c, str) for c in classes):
            raise ArtifactError(f"{where}: 'classes' must be a non-empty list of label strings")
        env = data.get("env", "")
        if not isinstance(env, str):
            raise ArtifactError(f"{where}: 'env' must be a task name string")
        mapping = data["mapping"]
        if not isinstance(mapping, Mapping) or not all(isinstance(v, str) for v in mapping.values()):
            raise ArtifactError(f"{where}: 'mapping' must be an object of label -> triple string")
        missing = [c for c in classes if c not in mapping]
        if missing:
            raise ArtifactError(f"{where}: mapping has no triple for classes {missing}")
        return cls(
            kind=str(data["kind"]),
            classes=list(classes),
            mapping=dict(mapping),
            mapping_version=int(data.get("mapping_version", 1)),
            preprocessing=dict(data.get("preprocessing", {})),
            metrics=dict(data.get("metrics", {})),
            snapshot=dict(data.get("snapshot", {})),
            params=dict(data.get("params", {})),
            created_at=str(data.get("created_at", "")),
            code_version=str(data.get("code_version", "")),
            files=dict(data.get("files", {})),
            env=env,
            format_version=version,
        )


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _iter_files(folder: Path) -> Iterator[Path]:
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != MANIFEST:
            yield p


def code_version() -> str:
    """Package version plus the git commit when run from a checkout."""
    from importlib import metadata

    try:
        version = metadata.version("dasip-studio")
    except metadata.PackageNotFoundError:
        version = "0+unknown"
    head = Path(__file__).resolve().parent.parent / ".git" / "HEAD"
    try:
        ref = head.read_text().strip()
        if ref.startswith("ref: "):
            ref_path = head.parent / ref[5:]
            ref = ref_path.read_text().strip() if ref_path.exists() else ""
        if ref:
            version += f"+g{ref[:10]}"
    except OSError:
        pass
    return version


def now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


@contextmanager
def write_artifact(dest: str | os.PathLike[str], manifest: Manifest, overwrite: bool = False) -> Iterator[Path]:
    """Write an artifact atomically.

    Yields a temporary folder beside ``dest``; the caller puts the weights and other files in it.
    On exit the file hashes are recorded, manifest.json is written and the folder is renamed to
    ``dest`` in one step, so a crash leaves no half-written artifact at ``dest``.
    """
    dest = Path(dest)
    if dest.exists() and not overwrite:
        raise ArtifactError(f"{dest}: already exists")
    with atomic_path(dest, folder=True) as tmp:
        yield tmp
        manifest.files = {str(p.relative_to(tmp)): sha256_file(p) for p in _iter_files(tmp)}
        if not manifest.created_at:
            manifest.created_at = now_iso()
        if not manifest.code_version:
            manifest.code_version = code_version()
        text = json.dumps(manifest.to_dict(), indent=2, sort_keys=False)
        (tmp / MANIFEST).write_text(text + "\n")


def read_manifest(path: str | os.PathLike[str], verify: bool = True) -> Manifest:
    """Read and check an artifact's manifest; with ``verify`` also every file's sha256."""
    folder = Path(path)
    if not folder.is_dir():
        raise ArtifactError(f"{folder}: no such artifact folder")
    mpath = folder / MANIFEST
    if not mpath.is_file():
        raise ArtifactError(f"{folder}: no {MANIFEST} (not a classifier artifact)")
    try:
        data = json.loads(mpath.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{mpath}: manifest is not valid JSON ({exc})") from None
    manifest = Manifest.from_dict(data, where=str(folder))
    if verify:
        for rel, digest in manifest.files.items():
            fpath = (folder / rel).resolve()
            if folder.resolve() not in fpath.parents:
                raise ArtifactError(f"{folder}: manifest names a file outside the artifact: {rel!r}")
            if not fpath.is_file():
                raise ArtifactError(f"{folder}: file {rel!r} named in the manifest is missing")
            if sha256_file(fpath) != digest:
                raise ArtifactError(f"{folder}: file {rel!r} is damaged (sha256 does not match the manifest)")
    return manifest


def update_mapping(path: str | os.PathLike[str], mapping: Mapping[str, str], note: str = "") -> Manifest:
    """Write a new version of an artifact's mapping in place (manifest rewritten atomically)."""
    folder = Path(path)
    manifest = read_manifest(folder, verify=False)
    # checked here: a non-string triple would make the rewritten manifest unreadable
    if not isinstance(mapping, Mapping) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in mapping.items()
    ):
        raise ArtifactError(f"{folder}: new mapping must be an object of label -> triple string")
    missing = [c for c in manifest.classes if c not in mapping]
    if missing:
        raise ArtifactError(f"{folder}: new mapping has no triple for classes {missing}")
    history = list(manifest.metrics.get("mapping_history", []))
    history.append({"version": manifest.mapping_version, "mapping": manifest.mapping, "replaced_at": now_iso()})
    manifest.metrics["mapping_history"] = history
    if note:
        manifest.metrics["mapping_note"] = note
    manifest.mapping = dict(mapping)
    manifest.mapping_version += 1
    write_text_atomic(folder / MANIFEST, json.dumps(manifest.to_dict(), indent=2) + "\n")
    return manifest


def committee_files(manifest: Manifest) -> list[str]:
    """The weight files of the committee's added members, as the trainers list them in ``params.committee``
    (empty: trained without a committee). Plain manifest data, so the studio reads it without torch."""
    committee = manifest.params.get("committee")
    files = committee.get("files") if isinstance(committee, Mapping) else None
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        return []
    return list(files)


Loader = Callable[[Path, Manifest], Classifier]
_LOADERS: dict[str, Loader] = {}
# Kinds whose loader lives in a module imported on first use (keeps torch/transformers off start-up).
_LAZY_KINDS: dict[str, str] = {
    "cnn": "classifiers.cnn",
    "resnet18": "classifiers.cnn",
    "fewshot-vlm": "classifiers.vlm.fewshot",
    "lora-vlm": "classifiers.vlm.lora",
}


def register_kind(kind: str, loader: Loader) -> None:
    _LOADERS[kind] = loader


def load_artifact(path: str | os.PathLike[str], **options: Any) -> Classifier:
    """Load any artifact kind; a damaged or foreign artifact raises ArtifactError."""
    folder = Path(path)
    manifest = read_manifest(folder)
    if manifest.kind not in _LOADERS and manifest.kind in _LAZY_KINDS:
        import importlib

        importlib.import_module(_LAZY_KINDS[manifest.kind])
    loader = _LOADERS.get(manifest.kind)
    if loader is None:
        raise ArtifactError(f"{folder}: unknown artifact kind {manifest.kind!r}")
    try:
        return loader(folder, manifest, **options) if options else loader(folder, manifest)
    except ArtifactError:
        raise
    except Exception as exc:  # a loader failing on bad weights is a damaged artifact to the user
        raise ArtifactError(f"{folder}: could not load {manifest.kind} artifact: {exc}") from exc


def zip_artifact(path: str | os.PathLike[str], out: str | os.PathLike[str]) -> Path:
    """Zip an artifact folder (verified first) to ``out`` atomically; returns the zip path."""
    import zipfile

    folder = Path(path)
    read_manifest(folder)
    out = Path(out)
    with atomic_path(out) as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for p in [folder / MANIFEST, *_iter_files(folder)]:
            zf.write(p, arcname=f"{folder.name}/{p.relative_to(folder)}")
    return out
