"""End to end: recorded episodes (policy.record) -> import -> simulated annotators -> snapshot -> train-cnn job
through the queue -> an artifact in the registry; round trip through classifiers.artifact.load_artifact.

Lift's phases (far, near, grasping/lifting, lifted) are visible at the CNN's 32 px, so its artifact must clearly
beat the majority-class baseline on the held-out episodes. Push-T is four fifths C (pushing in contact, see
docs/envs.md) and its agent is a few pixels at 32 px: beating always answering C takes about 200 episodes
(bench/classifier_study.py, bench/cnn.py: minutes of training), so the Push-T run here checks the pipeline and
the round trip on 4 episodes, and tests/policy/runtime/test_committed_classifier.py checks the committed Push-T
artifact against the majority answer on freshly recorded episodes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.jobs import service
from tests.support.app import client_for, make_user
from tests.support.jobs import wait_finished
from tests.support.paths import ROOT

pytestmark = pytest.mark.slow
RECORD = "from policy.record import record; import sys; record(sys.argv[1], int(sys.argv[2]), sys.argv[3], " \
         "seed=int(sys.argv[4]), image_size=int(sys.argv[5]), progress=False)"


@pytest.fixture
def backend() -> str:
    return "sqlite"


@pytest.fixture(scope="session")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Push-T (4 episodes, 96 px) and Lift (6 episodes, 84 px), recorded at once in two processes (MuJoCo's
    OSMesa renderer stays out of the test process). The folder names become the episode names, which fix the
    episode-level split."""
    root = tmp_path_factory.mktemp("recorded")
    jobs = {"pusht-4": ("4", "96"), "lift-6": ("6", "84")}
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa"), "OMP_NUM_THREADS": "1"}
    procs = {}
    for name, (n, size) in jobs.items():
        cmd = [sys.executable, "-c", RECORD, name.split("-")[0], n, str(root / name), "0", size]
        procs[name] = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    for name, proc in procs.items():
        out, _ = proc.communicate(timeout=600)
        assert proc.returncode == 0, f"recording {name} failed:\n{out.decode(errors='replace')[-3000:]}"
    return {name.split("-")[0]: root / name for name in jobs}


def _train(app, db, settings, worker, project: str, params: dict) -> dict:  # type: ignore[no-untyped-def]
    client = client_for(app, make_user(db, f"res-{project}", "researcher"))
    r = client.post("/api/jobs", json={"kind": "train-cnn", "params": {"project": project, **params}})
    assert r.status_code == 201, r.text
    worker()
    job = wait_finished(db, r.json()["id"], timeout=600)
    assert job["status"] == "succeeded", job["error"]
    return job


def _round_trip(db, settings, job: dict) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    """The loaded artifact predicts exactly what the job's evaluation stored, on the snapshot's test frames."""
    from app.services.snapshots import load_snapshot
    from classifiers.artifact import load_artifact

    folder = settings.artifacts_dir / job["artifacts"][0]
    snap = load_snapshot(job["snapshot_id"], db, settings)
    test = [i for i, r in enumerate(snap.rows) if r.split == "test"]
    stored = json.loads((folder / "predictions.json").read_text())
    assert stored["index"] == test  # the job evaluated the same held-out frames, in the same order
    probs = load_artifact(folder).predict([snap.images[i] for i in test])
    np.testing.assert_allclose(probs, np.asarray(stored["probs"]), rtol=0, atol=1e-6)
    assert (probs.argmax(1) == np.asarray(stored["probs"]).argmax(1)).all()
    consensus = np.array([snap.class_index[snap.rows[i].label] for i in test])
    return probs, consensus


def test_lift_cnn_beats_the_majority_baseline_and_round_trips(app, db, settings, recordings, worker) -> None:
    from app.services.imports import import_path
    from app.services.projects import create_project
    from app.services.simulate import simulate_annotators
    from classifiers.artifact import ArtifactError, load_artifact

    create_project(db, "lift", k=3)
    imported = import_path(db, settings, "lift", recordings["lift"], every=1)
    assert imported.episodes == 6
    simulate_annotators(db, "lift", users=5, accuracy=0.85, seed=0)  # 3 votes per frame, 85 % accurate
    job = _train(app, db, settings, worker, "lift", {"epochs": 40, "latency_runs": 50})
    summary = job["result"]["summary"]
    assert summary["n"] >= 20  # a whole held-out episode
    assert summary["accuracy"] >= summary["baseline_accuracy"] + 0.2, summary
    probs, consensus = _round_trip(db, settings, job)
    assert float((probs.argmax(1) == consensus).mean()) == pytest.approx(summary["accuracy"], abs=1e-6)

    # damaged artifacts are refused with the file named
    folder = settings.artifacts_dir / job["artifacts"][0]
    weights = folder / "model.safetensors"
    good = weights.read_bytes()
    weights.write_bytes(good[:-7] + b"\x00" * 7)
    with pytest.raises(ArtifactError, match=r"file 'model.safetensors' is damaged"):
        load_artifact(folder)
    weights.unlink()
    with pytest.raises(ArtifactError, match=r"'model.safetensors' named in the manifest is missing"):
        load_artifact(folder)
    weights.write_bytes(good)
    (folder / "manifest.json").write_text("{not json")
    with pytest.raises(ArtifactError, match=r"manifest is not valid JSON"):
        load_artifact(folder)


def test_pusht_cnn_job_runs_end_to_end(app, db, settings, recordings, worker) -> None:
    from app.services.imports import import_path
    from app.services.projects import create_project
    from app.services.simulate import simulate_annotators

    create_project(db, "pusht", k=1)
    import_path(db, settings, "pusht", recordings["pusht"], every=3)
    simulate_annotators(db, "pusht", users=2, accuracy=0.85, seed=0)
    job = _train(app, db, settings, worker, "pusht", {"epochs": 5, "latency_runs": 20})
    assert job["result"]["summary"]["n"] > 0 and job["result"]["summary"]["latency_median_ms"] > 0
    _round_trip(db, settings, job)
    [row] = service.get_job(db, job["id"], log_after=None)["artifacts"]
    assert (settings.artifacts_dir / row / "confusion_matrix.png").is_file()
