"""Import episodes into a project: any format of policy.episodes' importers -> episode store -> frames.

`import_path` converts the source into a native episode store under the data dir's datasets/, picks the frames
to label (`extract_frames`: every n-th step plus adaptive picks, with reasons), stores each frame image once
(content-addressed) with the oracle phase when the store has one, and adds dataset, episodes, frames, slots and
empty consensus rows in ONE transaction. On any error nothing stays behind: no rows, no store, no new images.

With `create` a missing project is made (default label set, k = 3) inside that same transaction, so a failed
import leaves no empty project either.

Uploads: `save_upload` saves the file under a generated name in uploads/up-<token>/ and checks what is cheap
to check (type, size, project, a zip's directory); `import_saved` unpacks it (every zip member checked) and
imports it as above. `import_upload` does both in the request and removes the upload whatever happened; the
`import` job kind (app.jobs.kinds.imports) does the second half in the background for large files.
"""

from __future__ import annotations

import logging
import re
import shutil
import time
import uuid
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from sqlalchemy import func
from sqlmodel import Session, select

from app.core.config import Settings
from app.core.db import Database
from app.models import Consensus, Dataset, Episode, Frame, FrameSlot, Project
from app.services import images
from app.services.errors import BadRequest, Invalid, NotFound, ServiceError, TooLarge, UnsupportedType
from app.services.presets import preset_for_env
from app.services.projects import DEFAULT_LABELS, check_project_name, get_project

log = logging.getLogger(__name__)

UPLOAD_SUFFIXES = {".zip", ".hdf5", ".h5", ".mp4", ".webm", ".mkv", ".avi", ".mov"}
DEFAULT_UPLOAD_LIMIT = 2 * 1024**3  # bytes, also for the unpacked size of a zip
MAX_ZIP_MEMBERS = 200_000
UPLOAD_TOKEN_RE = re.compile(r"^[0-9a-f]{32}$")
UNREFERENCED_UPLOAD_AGE_S = 24 * 3600  # an upload folder no live import job names is removed after this

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class ImportResult:
    project: str
    dataset_id: int
    name: str
    source_format: str
    episodes: int
    frames: int
    new_images: int

    def as_dict(self) -> dict:
        return self.__dict__.copy()


def _store_name(source: Path) -> str:
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", source.name)[:80].strip("._") or "dataset"
    return stem


# The tables an import fills; their planner statistics are refreshed after it (Database.refresh_statistics).
IMPORTED_TABLES = ("episode", "frame", "frame_slot", "consensus")


def import_path(
    db: Database,
    settings: Settings,
    project_name: str,
    source: str | Path,
    *,
    every: int = 5,
    adaptive: bool = True,
    created_by: int | None = None,
    create: bool = False,
    display_name: str | None = None,
    progress: Progress | None = None,
    check: Callable[[], None] | None = None,
) -> ImportResult:
    """Import one source (a file or folder in any supported format) into the project.

    `progress(fraction, message)` hears of each stage and of the frames stored; `check()` is called between
    frames and may raise to stop the import (a cancelled job): everything written so far is removed."""
    if every < 1:
        raise Invalid(f"every: must be at least 1, not {every}")
    source = Path(source)
    if create:
        check_project_name(project_name)  # the project itself is created inside the import's transaction
    else:
        with db.read() as session:
            get_project(session, project_name)

    settings.datasets_dir.mkdir(parents=True, exist_ok=True)
    store_dir = f"ds-{uuid.uuid4().hex[:16]}"
    dest = settings.datasets_dir / store_dir
    new_files: list[Path] = []
    label = display_name or source.name
    say = progress or (lambda _f, _m: None)
    try:
        fmt, store, picks = _read_source(source, dest, every, adaptive, label, say)
        frame_rows = _store_frames(settings, store, picks, new_files, label, say, check)
        say(0.92, f"{label}: writing {store.n_episodes} episodes and {len(frame_rows)} frames to the database")
        batch = _ImportBatch(label, store_dir, fmt, every, adaptive, created_by, store, frame_rows, len(new_files))

        def tx(session: Session) -> ImportResult:
            return _insert_import(session, project_name, create, batch)

        # With `create`, two imports may race to create the same project: the loser runs again and finds it.
        result = db.run_write(tx, attempts=3 if create else 1)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        for path in new_files:
            path.unlink(missing_ok=True)
        raise
    db.refresh_statistics(IMPORTED_TABLES)
    return result


def _read_source(source: Path, dest: Path, every: int, adaptive: bool, label: str, say: Progress) -> tuple:
    """Convert the source into an episode store at `dest` and pick its frames: (format, store, picks)."""
    from policy.episodes import EpisodeFormatError
    from policy.episodes.extract import extract_frames
    from policy.episodes.importers import detect_format, import_to_store

    try:
        fmt = detect_format(source)
        say(0.05, f"{label}: reading it as {fmt} into an episode store")
        store = import_to_store(source, dest)
        picks = extract_frames(store, every=every, adaptive=adaptive)
    except EpisodeFormatError as exc:
        raise Invalid(str(exc)) from None
    if not store.image_keys:
        raise Invalid(f"{label}: holds no image array, so there is nothing to label")
    return fmt, store, picks


def _store_frames(settings: Settings, store, picks: list, new_files: list[Path], label: str, say: Progress,
                  check: Callable[[], None] | None) -> list[dict]:
    """Store each picked frame's image (content-addressed, once) and return one row per frame; images new to
    the frame store are appended to `new_files` as they are written, so a failure can remove them."""
    image_key = "img" if "img" in store.image_keys else store.image_keys[0]
    letters = store.phase_letters
    phases = store.load(["phase"])["phase"] if "phase" in store.keys else None
    frame_rows: list[dict] = []
    say(0.3, f"{label}: {store.n_episodes} episodes; storing {len(picks)} frames")
    # a stop is looked for at every 2% of the frames, progress said at every 10% (each message is a log line)
    check_every, say_every = max(len(picks) // 50, 1), max(len(picks) // 10, 1)
    for n, pick in enumerate(picks):
        if check is not None and n % check_every == 0:
            check()
        if n and n % say_every == 0:
            say(0.3 + 0.6 * n / len(picks), f"{label}: {n} of {len(picks)} frames stored")
        img = store.frame(pick.episode, pick.index, image_key)
        digest, ext, new = images.store_image(settings.frames_dir, img)
        if new:
            new_files.append(images.image_path(settings.frames_dir, digest, ext))
        phase = None
        if phases is not None:
            code = int(phases[store.episodes[pick.episode].start + pick.index])
            phase = letters[code] if 0 <= code < len(letters) else None
        frame_rows.append(
            {"episode": pick.episode, "index": pick.index, "reason": pick.reason, "hash": digest, "ext": ext,
             "h": int(img.shape[0]), "w": int(img.shape[1]), "phase": phase}
        )
    return frame_rows


@dataclass(frozen=True)
class _ImportBatch:
    """What one import writes to the database, gathered before its transaction."""

    name: str
    store_dir: str
    fmt: str
    every: int
    adaptive: bool
    created_by: int | None
    store: object  # policy.episodes.store.EpisodeStore
    frame_rows: list[dict]
    new_images: int


def _insert_import(session: Session, project_name: str, create: bool, b: _ImportBatch) -> ImportResult:
    """Dataset, episodes, frames, slots and empty consensus rows of one import (inside its one transaction)."""
    store = b.store
    project = _project_for_import(session, project_name, create, b.created_by, str(store.attrs.get("env") or ""))
    dataset = Dataset(
        project_id=project.id, name=b.name[:255], store_dir=b.store_dir, source_format=b.fmt, every=b.every,
        adaptive=b.adaptive, created_by=b.created_by,
    )
    session.add(dataset)
    session.flush()
    next_pos = session.exec(
        select(func.coalesce(func.max(Episode.position), -1)).where(Episode.project_id == project.id)
    ).one() + 1
    seq = session.exec(
        select(func.coalesce(func.max(Frame.seq), -1)).where(Frame.project_id == project.id)
    ).one() + 1
    stem = _unique_stem(session, project, _store_name(Path(b.name)))
    episode_ids: dict[int, int] = {}
    for offset, info in enumerate(store.episodes):
        ep = Episode(
            project_id=project.id, dataset_id=dataset.id, source_index=info.index,
            position=next_pos + offset, name=f"{stem}/ep{info.index:04d}", length=info.length,
            env=str(info.env or store.attrs.get("env") or "")[:64],
            seed=int(info.seed) if isinstance(info.seed, int) else None,
            success=bool(info.success) if info.success is not None else None,
        )
        session.add(ep)
        session.flush()
        episode_ids[info.index] = ep.id
    frames = []
    for row in sorted(b.frame_rows, key=lambda r: (r["episode"], r["index"])):
        frames.append(Frame(
            project_id=project.id, episode_id=episode_ids[row["episode"]], index=row["index"], seq=seq,
            image_hash=row["hash"], image_ext=row["ext"], width=row["w"], height=row["h"],
            phase=row["phase"], pick_reason=row["reason"][:64],
        ))
        seq += 1
    session.add_all(frames)
    session.flush()
    session.add_all(
        [FrameSlot(frame_id=f.id, slot=s) for f in frames for s in range(project.k)]
        + [Consensus(frame_id=f.id, project_id=project.id) for f in frames]
    )
    dataset.n_episodes, dataset.n_frames = len(episode_ids), len(frames)
    session.add(dataset)
    session.flush()
    return ImportResult(project.name, dataset.id, b.name, b.fmt, len(episode_ids), len(frames), b.new_images)


def _project_for_import(session: Session, name: str, create: bool, created_by: int | None, env: str = "") -> Project:
    """The project to import into; with `create`, a missing one is made here (k = 3; the label set and
    guidelines of the recorded task's preset, else the paper's), so a failed import rolls it back too and leaves
    no empty project."""
    try:
        return get_project(session, name)
    except NotFound:
        if not create:
            raise
    preset = preset_for_env(env)
    labels = preset["labels"] if preset else DEFAULT_LABELS
    project = Project(name=name, title=name, labels=[dict(x) for x in labels], k=3, created_by=created_by,
                      guidelines=preset["guidelines"] if preset else "")
    session.add(project)
    session.flush()
    return project


def _unique_stem(session: Session, project: Project, stem: str) -> str:
    taken = set(
        session.exec(
            select(Episode.name).where(Episode.project_id == project.id, Episode.name.like(f"{stem}%/ep%"))
        ).all()
    )
    stems = {name.rsplit("/ep", 1)[0] for name in taken}
    if stem not in stems:
        return stem
    n = 2
    while f"{stem}-{n}" in stems:
        n += 1
    return f"{stem}-{n}"


# --- uploads ---


def _open_zip(archive: Path, limit: int, label: str) -> tuple[zipfile.ZipFile, list[zipfile.ZipInfo]]:
    """The archive and its members, every member checked: no absolute paths, no '..', no links, bounded size.
    Reads only the zip's directory, so an upload that will be imported later is refused while its sender waits."""
    try:
        zf = zipfile.ZipFile(archive)
    except (zipfile.BadZipFile, OSError):
        raise BadRequest(f"{label}: not a readable zip file") from None
    try:
        members = zf.infolist()
        if len(members) > MAX_ZIP_MEMBERS:
            raise BadRequest(f"{label}: more than {MAX_ZIP_MEMBERS} files in the archive")
        total = 0
        for m in members:
            name = PurePosixPath(m.filename)
            mode = (m.external_attr >> 16) & 0o170000
            if name.is_absolute() or ".." in name.parts or "\\" in m.filename or re.match(r"^[A-Za-z]:", m.filename):
                raise BadRequest(f"{label}: unsafe path {m.filename!r} in the archive")
            if mode == 0o120000:
                raise BadRequest(f"{label}: symbolic link {m.filename!r} in the archive")
            total += m.file_size
            if total > limit:
                raise TooLarge(f"{label}: unpacks to more than {limit} bytes")
    except BaseException:
        zf.close()
        raise
    return zf, members


def _safe_unzip(archive: Path, out: Path, limit: int, label: str) -> Path:
    """Unpack an archive that `_open_zip` accepts into `out`; returns the folder to import."""
    zf, members = _open_zip(archive, limit, label)
    with zf:
        out.mkdir(parents=True)
        try:
            for m in members:
                target = out / m.filename
                if m.is_dir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                with zf.open(m) as src, open(target, "wb") as dst:
                    shutil.copyfileobj(src, dst, 1 << 20)
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise BadRequest(f"{label}: damaged zip file ({exc})") from None
    # A zip of one folder: import that folder.
    entries = [e for e in out.iterdir() if not e.name.startswith(".") and e.name != "__MACOSX"]
    if len(entries) == 1 and entries[0].is_dir() and not _looks_like_zarr(out):
        return entries[0]
    return out


def _looks_like_zarr(folder: Path) -> bool:
    return any((folder / n).exists() for n in (".zgroup", "zarr.json", "meta"))


@dataclass(frozen=True)
class SavedUpload:
    """An upload saved and checked under uploads/up-<token>/, waiting to be imported (now or by a job)."""

    token: str
    display: str  # the sender's file name: messages name it, never the server's path
    suffix: str

    @property
    def name(self) -> str:
        """The dataset's name: the file name, without .zip for an archive of a folder."""
        return self.display.removesuffix(".zip") if self.suffix == ".zip" else self.display


def upload_folder(settings: Settings, token: str) -> Path:
    """The folder of a saved upload; `token` must be one save_upload made (32 hex digits), never a path."""
    if not isinstance(token, str) or not UPLOAD_TOKEN_RE.match(token):
        raise Invalid(f"upload: {token!r} is not an upload id")
    return settings.uploads_dir / f"up-{token}"


def save_upload(
    db: Database,
    settings: Settings,
    project_name: str,
    filename: str,
    stream: BinaryIO,
    *,
    limit: int = DEFAULT_UPLOAD_LIMIT,
    create: bool = False,
) -> SavedUpload:
    """Save an uploaded file under a generated name and check what can be checked without importing it: type,
    size, project, and for a zip its directory. On any error nothing stays behind."""
    display = PurePosixPath((filename or "upload").replace("\\", "/")).name[:255] or "upload"
    suffix = PurePosixPath(display).suffix.lower()
    if suffix not in UPLOAD_SUFFIXES:
        raise UnsupportedType(
            f"{display}: unsupported file type {suffix or '(none)'!r}; upload one of {', '.join(sorted(UPLOAD_SUFFIXES))}"
            " (a folder dataset or image folder goes in a .zip)"
        )
    if create:
        check_project_name(project_name)
    else:
        with db.read() as session:
            get_project(session, project_name)
    settings.uploads_dir.mkdir(parents=True, exist_ok=True)
    saved = SavedUpload(uuid.uuid4().hex, display, suffix)
    work = upload_folder(settings, saved.token)
    work.mkdir()
    try:
        size = 0
        with open(work / f"upload{suffix}", "wb") as out:
            while chunk := stream.read(1 << 20):
                size += len(chunk)
                if size > limit:
                    raise TooLarge(f"{display}: larger than the upload limit of {limit} bytes")
                out.write(chunk)
        if size == 0:
            raise BadRequest(f"{display}: the file is empty")
        if suffix == ".zip":
            _open_zip(work / "upload.zip", limit, display)[0].close()
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return saved


def import_saved(
    db: Database,
    settings: Settings,
    project_name: str,
    saved: SavedUpload,
    folder: Path,
    *,
    every: int = 5,
    adaptive: bool = True,
    created_by: int | None = None,
    limit: int = DEFAULT_UPLOAD_LIMIT,
    create: bool = False,
    progress: Progress | None = None,
    check: Callable[[], None] | None = None,
) -> ImportResult:
    """Import a saved upload whose folder is `folder` (its place under uploads/, or wherever a job moved it).
    The caller removes the folder; a second call on the same folder (a requeued job) unpacks afresh."""
    source = folder / f"upload{saved.suffix}"
    try:
        if not source.is_file():
            raise Invalid(f"{saved.display}: the uploaded file is gone from the server")
        if saved.suffix == ".zip":
            shutil.rmtree(folder / "unpacked", ignore_errors=True)
            if progress is not None:
                progress(0.01, f"{saved.display}: unpacking")
            source = _safe_unzip(source, folder / "unpacked", limit, saved.display)
        return import_path(
            db, settings, project_name, source, every=every, adaptive=adaptive, created_by=created_by, create=create,
            display_name=saved.name, progress=progress, check=check,
        )
    except ServiceError as exc:
        # Messages name the user's file, never the server's generated path.
        exc.message = _alias(exc.message, folder, saved)
        raise
    except Exception as exc:
        if check is not None:
            check()  # a stop that arrived meanwhile explains the error best (the job's runner reads it)
        log.exception("import of upload %s failed", saved.display)
        raise Invalid(f"{saved.display}: cannot be imported ({type(exc).__name__}: "
                      f"{_alias(str(exc), folder, saved)})") from None


def import_upload(
    db: Database,
    settings: Settings,
    project_name: str,
    filename: str,
    stream: BinaryIO,
    *,
    every: int = 5,
    adaptive: bool = True,
    created_by: int | None = None,
    limit: int = DEFAULT_UPLOAD_LIMIT,
    create: bool = False,
) -> ImportResult:
    """Save, check and import an upload in this request; the upload is always removed after.
    `create`: a missing project is created in the import's transaction (nothing of it stays if the import fails)."""
    saved = save_upload(db, settings, project_name, filename, stream, limit=limit, create=create)
    folder = upload_folder(settings, saved.token)
    try:
        return import_saved(db, settings, project_name, saved, folder, every=every, adaptive=adaptive,
                            created_by=created_by, limit=limit, create=create)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def sweep_uploads(settings: Settings, keep: set[str], now: float | None = None,
                  age_s: float = UNREFERENCED_UPLOAD_AGE_S) -> list[str]:
    """Remove upload folders older than `age_s` whose token is not in `keep` (the uploads of import jobs still
    queued): what a job cancelled before it ran, or a server stopped mid-upload, left behind."""
    root = settings.uploads_dir
    if not root.is_dir():
        return []
    now = time.time() if now is None else now
    removed = []
    for entry in root.iterdir():
        token = entry.name.removeprefix("up-")
        if not entry.name.startswith("up-") or token in keep:
            continue
        try:
            old = now - entry.stat().st_mtime > age_s
        except OSError:
            continue
        if old:
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry.name)
    return removed


def _alias(message: str, work: Path, saved: SavedUpload) -> str:
    """`message` with the server's paths of the upload replaced by the sender's file name. The saved file is
    replaced with its suffix (upload.mp4 -> clip.mp4, not clip.mp4.mp4)."""
    for prefix in (str(work / "unpacked"), str(work / f"upload{saved.suffix}"), str(work)):
        message = message.replace(prefix, saved.display)
    return message


def list_datasets(db: Database, project_name: str) -> list[dict]:
    with db.read() as session:
        project = get_project(session, project_name)
        rows = session.exec(select(Dataset).where(Dataset.project_id == project.id).order_by(Dataset.id)).all()
    return [
        {"id": d.id, "name": d.name, "format": d.source_format, "every": d.every, "adaptive": d.adaptive,
         "episodes": d.n_episodes, "frames": d.n_frames, "created_at": d.created_at.isoformat()}
        for d in rows
    ]
