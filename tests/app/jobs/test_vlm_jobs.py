"""The VLM kinds through the queue on the tiny offline Qwen2.5-VL (classifiers.vlm.tiny): a few-shot build and a
LoRA fine-tune with progress, artifacts the common loader reads, a cancel mid-training, a missing model."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from app.jobs import service
from app.jobs.submit import submit_job
from tests.support.jobs import labelled_project, log_text, wait_finished, wait_for

pytestmark = pytest.mark.slow
TINY = {"image_size": 56}  # the tiny model's processor budget: 4 tokens an image
LORA_FAST = {**TINY, "micro_batch_size": 2, "batch_size": 4, "lr": 5e-3}


@pytest.fixture
def backend() -> str:
    return "sqlite"


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from classifiers.vlm.tiny import build_tiny_qwen25vl

    return build_tiny_qwen25vl(tmp_path_factory.mktemp("vlm") / "tiny-qwen25vl")


@pytest.fixture
def vlm_project(db, settings, toy_store, tiny_model) -> str:  # type: ignore[no-untyped-def]
    models = settings.data_dir / "models"
    models.mkdir()
    (models / "tiny").symlink_to(tiny_model, target_is_directory=True)
    return labelled_project(db, settings, toy_store, every=4)


def submit(db, settings, kind, params):  # type: ignore[no-untyped-def]
    return submit_job(db, settings, kind, {"project": "toy", "model": "tiny", **params}, owner_id=None)


def test_fewshot_and_lora_jobs_run_through_the_queue(db, settings, vlm_project, worker) -> None:
    from classifiers.artifact import load_artifact

    fewshot = submit(db, settings, "fewshot-vlm", {**TINY, "shots": 1, "study_shots": [1, 2]})
    lora = submit(db, settings, "lora-vlm", {**LORA_FAST, "epochs": 1, "max_steps": 3, "quantization": "nf4"})
    assert service.get_job(db, fewshot)["queue"] == "cpu"  # no GPU worker is up
    worker()
    for job_id, kind in ((fewshot, "fewshot-vlm"), (lora, "lora-vlm")):
        job = wait_finished(db, job_id, timeout=300)
        assert job["status"] == "succeeded", job["error"]
        log = log_text(db, job_id)
        assert "runs unquantised (float32) on the CPU" in log
        [art] = job["artifacts"]
        clf = load_artifact(settings.artifacts_dir / art)
        assert clf.classes == ["I", "N", "G", "S", "C", "E"]
        probs = clf.predict([np.zeros((32, 32, 3), np.uint8)])
        assert probs.shape == (1, 6) and abs(float(probs.sum()) - 1) < 1e-4
        assert service.list_jobs(db, kind=kind)[0]["artifacts"] == [art]
    assert re.search(r"evaluated \d+/\d+ frames", log_text(db, fewshot))  # progress of the evaluation
    assert [r["shots"] for r in service.get_job(db, fewshot)["result"]["summary"]["shots_study"]] == [1, 2]
    lora_log = log_text(db, lora)
    assert "step 3/3" in lora_log and "quantization 'nf4' needs CUDA" in lora_log


def test_a_lora_job_cancels_mid_training(db, settings, vlm_project, worker) -> None:
    job_id = submit(db, settings, "lora-vlm", {**LORA_FAST, "epochs": 200})
    worker()
    wait_for(lambda: re.search(r"step [1-9]\d*/", log_text(db, job_id)), 300, what="the first LoRA steps")
    service.cancel_job(db, job_id, None, None)
    job = wait_finished(db, job_id, timeout=120)
    assert job["status"] == "cancelled" and job["artifacts"] == []
    assert not (settings.artifacts_dir).exists() or not any(settings.artifacts_dir.iterdir())


def test_a_vlm_job_without_a_model_fails_with_a_clear_message(db, settings, toy_store, worker, monkeypatch) -> None:
    monkeypatch.delenv("DASIP_VLM_PATH", raising=False)
    labelled_project(db, settings, toy_store, every=8)
    job_id = submit_job(db, settings, "fewshot-vlm", {"project": "toy", **TINY}, owner_id=None)
    worker()
    job = wait_finished(db, job_id)
    assert job["status"] == "failed"
    assert "no VLM model on worker" in job["error"] and "DASIP_VLM_PATH" in job["error"]
