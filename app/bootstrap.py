"""First run: migrate, create the admin, and on a new data dir a demo project to label.

Called by `dasip serve` (and so by `make run`). The admin's password comes from DASIP_ADMIN_PASSWORD, else it is
generated and printed once (it is never stored in plain text). The demo (DASIP_DEMO on, the default): a few Push-T
episodes recorded with the scripted expert (`policy.record.record`), imported into project "demo" with the usual
frame extraction. A marker file in the data dir remembers that the first run happened.
"""

from __future__ import annotations

import logging
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from sqlmodel import select

from app.core.config import Settings
from app.core.db import DatabaseError, get_database, migrate
from app.core.security import generate_password
from app.models import Role, User
from app.services.artifacts import import_artifact
from app.services.errors import ServiceError
from app.services.imports import import_path
from app.services.policies import REPO_CHECKPOINTS
from app.services.presets import PRESETS
from app.services.projects import create_project
from app.services.users import create_user

log = logging.getLogger(__name__)

MARKER = ".dasip-initialised"
ADMIN_NAME = "admin"
DEMO_PROJECT = "demo"
DEMO_EPISODES = 4
DEMO_SEED = 0
DEMO_IMAGE_SIZE = 256  # large enough to label comfortably; stored as PNG


class BootstrapError(Exception):
    """The first run cannot finish; the message says why."""


@dataclass
class BootstrapReport:
    admin_created: bool = False
    admin_password: str | None = None  # only when generated
    demo: str | None = None  # what happened to the demo project


def ensure_admin(settings: Settings, out=sys.stdout) -> tuple[bool, str | None]:  # type: ignore[no-untyped-def]
    db = get_database(settings)
    with db.read() as session:
        has_admin = session.exec(select(User.id).where(User.role == Role.admin.value)).first() is not None
    if has_admin:
        return False, None
    password = settings.admin_password
    generated = password is None
    if generated:
        password = generate_password()
    try:
        create_user(db, ADMIN_NAME, Role.admin, password)
    except ServiceError as exc:
        raise BootstrapError(f"cannot create the admin account: {exc.message}") from None
    if generated:
        print(f"Created the admin account: user {ADMIN_NAME!r}, password {password!r} (shown only now).", file=out)
    else:
        print(f"Created the admin account {ADMIN_NAME!r} with the password from DASIP_ADMIN_PASSWORD.", file=out)
    return True, password if generated else None


def record_demo(dest: Path, episodes: int = DEMO_EPISODES, seed: int = DEMO_SEED) -> Path:
    """Record Push-T expert episodes into an episode store at `dest` (policy.record)."""
    from policy.record import record  # the Push-T simulator: loaded only when a demo is recorded

    record("pusht", episodes, dest, seed=seed, image_size=DEMO_IMAGE_SIZE, progress=False)
    return dest


def make_demo(settings: Settings, out=sys.stdout) -> str:  # type: ignore[no-untyped-def]
    start = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix=".demo-", dir=settings.data_dir))
    try:
        try:
            store = record_demo(tmp / "pusht-demo")
        except ImportError as exc:
            return f"skipped: the Push-T recorder is not available ({exc})"
        db = get_database(settings)
        create_project(
            db, DEMO_PROJECT, title="Push-T demo", exist_ok=True, labels=PRESETS["pusht"]["labels"],
            guidelines=PRESETS["pusht"]["guidelines"],
            description=f"{DEMO_EPISODES} episodes of the scripted Push-T expert, recorded on first start.",
        )
        result = import_path(db, settings, DEMO_PROJECT, store, display_name="pusht-demo")
        imported = _import_repo_artifacts(db, settings)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    msg = (
        f"demo project {DEMO_PROJECT!r}: {result.episodes} Push-T episodes, {result.frames} frames to label "
        f"({time.perf_counter() - start:.1f} s)"
    )
    print(f"Created the {msg}.", file=out)
    if imported:
        print(f"Registered the committed classifier artifacts {', '.join(imported)} (checkpoints/): the Rollouts "
              "page can run them with the committed policies right away.", file=out)
    return msg


def _import_repo_artifacts(db, settings: Settings) -> list[str]:  # type: ignore[no-untyped-def]
    """The repo's committed CNN artifacts (checkpoints/*_cnn) into the registry, so a newcomer's Rollouts page has
    a classifier beside the committed policies; one that fails its checks is skipped (the demo never fails)."""
    names = []
    for folder in sorted(REPO_CHECKPOINTS.glob("*_cnn")) if REPO_CHECKPOINTS.is_dir() else []:
        try:
            import_artifact(db, settings, folder, name=f"{folder.name} (committed, checkpoints/{folder.name})")
            names.append(folder.name)
        except (ServiceError, OSError):
            continue
    return names


def bootstrap(settings: Settings, *, demo: bool | None = None, out=sys.stdout) -> BootstrapReport:  # type: ignore[no-untyped-def]
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    marker = settings.data_dir / MARKER
    first_run = not marker.exists()
    try:
        migrate(settings)
    except DatabaseError as exc:
        raise BootstrapError(str(exc)) from None
    report = BootstrapReport()
    report.admin_created, report.admin_password = ensure_admin(settings, out)
    want_demo = settings.demo if demo is None else demo
    if first_run and want_demo:
        try:
            report.demo = make_demo(settings, out)
        except ServiceError as exc:
            report.demo = f"failed: {exc.message}"
            print(f"The demo project could not be made: {exc.message}", file=out)
    marker.write_text("first run done; delete this file to make the demo project again on the next start\n")
    return report
