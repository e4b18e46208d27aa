"""Suite-wide settings (one thread, offline, offscreen) and the fixtures more than one folder needs: the one
Chromium, the migrated template databases, `db` / `app` / `worker` on whatever `settings` the folder's conftest
gives (tests/app, tests/app/jobs, tests/browser), and the tiny policy and CNN the rollout jobs run.

Area fixtures live in each folder's conftest; plain helpers in tests/support (README.md there)."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import shutil  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import pytest  # noqa: E402

from app.core.config import Settings  # noqa: E402
from app.core.db import Database, get_database  # noqa: E402
from app.jobs.worker import preload_triton  # noqa: E402
from tests.support.app import migrated_databases  # noqa: E402

# Conftests load at collection, before any test renders with MuJoCo: triton imported after OSMesa segfaults
# (app.jobs.worker.preload_triton), and the classifier and job tests import torchvision.
preload_triton()

# Debian's Chromium, driven by Playwright (never `playwright install`); headless, nothing from the network.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage"]


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread() -> None:
    try:
        import torch
    except ImportError:  # pragma: no cover
        return
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def chromium() -> Iterator[object]:
    """One Playwright driver and one Chromium for the whole session: Playwright's sync API refuses a second
    driver while one is running in the same thread, so every browser test shares this one (new contexts each)."""
    from playwright.sync_api import sync_playwright

    executable = shutil.which("chromium")
    if executable is None:
        pytest.fail("Debian's chromium is not on the PATH: `make sysdeps` (apt-get install chromium) installs it")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@pytest.fixture(scope="session")
def _databases(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """Migrated databases: {"sqlite": a file to copy per test, "postgres": a throwaway database, emptied per test}."""
    with migrated_databases(tmp_path_factory.mktemp("db-templates")) as out:
        yield out


@pytest.fixture
def db(settings: Settings) -> Database:
    return get_database(settings)


@pytest.fixture
def app(settings: Settings):  # type: ignore[no-untyped-def]
    from app.main import create_app

    return create_app(settings)


@pytest.fixture
def worker(settings: Settings) -> Iterator[Callable[..., Any]]:
    """Start in-process workers (the real Worker class and threads); all are stopped at the end."""
    from app.jobs.worker import Worker

    started: list[Worker] = []

    def start(**kwargs: Any) -> Worker:
        w = Worker(settings, kwargs.pop("queues", ["cpu"]), **kwargs).start()
        started.append(w)
        return w

    yield start
    for w in started:
        w.stop(timeout=60)


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random tiny Push-T policy written through the real checkpoint code."""
    from tests.support.policy import tiny_policy

    path = tmp_path_factory.mktemp("ckpt") / "pusht_tiny"
    tiny_policy().save_pretrained(path)
    return path


@pytest.fixture(scope="session")
def tiny_cnn(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CNN artifact trained for two epochs on real Push-T frames (oracle phases as labels)."""
    import numpy as np

    from classifiers.training import LabelledFrames, train_classifier
    from tests.support.runtime import CLASSES, MAPPING, expert_frames

    images, labels = expert_frames(episodes=2, every=3)
    split = np.random.default_rng(0).choice(["train", "val", "test"], size=len(labels), p=[0.7, 0.15, 0.15])
    out = tmp_path_factory.mktemp("artifacts") / "cnn"
    return train_classifier(LabelledFrames(images, labels, split, CLASSES, MAPPING),
                            out, kind="cnn", seed=0, epochs=2, patience=2,
                            latency_runs=2, device="cpu")


@pytest.fixture
def policy_id(settings: Settings, tiny_ckpt: Path) -> str:
    """The tiny policy imported into the policy registry."""
    from app.services.policies import import_policy

    return import_policy(settings, tiny_ckpt, "tiny push-t")


@pytest.fixture
def artifact_id(db: Database, settings: Settings, tiny_cnn: Path) -> str:
    """The CNN copied into the registry (folder + row), as a finished train-cnn job would leave it."""
    from app.models import Artifact
    from app.services.artifacts import new_artifact_id, summarize_metrics
    from classifiers.artifact import read_manifest

    art_id = new_artifact_id()
    dest = settings.artifacts_dir / art_id
    settings.artifacts_dir.mkdir(parents=True, exist_ok=True)
    shutil.copytree(tiny_cnn, dest)
    manifest = read_manifest(dest)
    with db.write() as session:
        session.add(Artifact(id=art_id, kind=manifest.kind, name="tiny cnn", path=f"artifacts/{art_id}",
                             classes=list(manifest.classes), metrics=summarize_metrics(manifest.metrics),
                             mapping_version=manifest.mapping_version))
    return art_id
