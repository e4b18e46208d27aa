"""Data-parallel LoRA training: torchrun with 2 CPU processes (gloo) on the tiny model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from classifiers.artifact import load_artifact, read_manifest
from classifiers.data import LabelledFrames
from classifiers.vlm.distributed import launch_data_parallel
from classifiers.vlm.errors import VLMError
from tests.support.vlm import CLASSES, MAPPING, frames


def test_two_gloo_processes_end_with_the_same_adapter(tiny_model: Path, tmp_path: Path) -> None:
    from safetensors.numpy import load_file

    images, labels = frames(12, seed=2)
    out, ranks = tmp_path / "ddp", tmp_path / "ranks"
    seen: list[tuple[float, str]] = []
    launch_data_parallel(LabelledFrames(images, labels, None, CLASSES, MAPPING),
                         out, nproc=2, model_path=str(tiny_model),
                         max_steps=2, batch_size=8, micro_batch_size=2, lr=1e-2, image_size=56,
                         evaluate_train=False, rank_state_dir=str(ranks), progress=lambda f, m: seen.append((f, m)),
                         timeout=300)
    a, b = load_file(str(ranks / "rank0.safetensors")), load_file(str(ranks / "rank1.safetensors"))
    assert a.keys() == b.keys() and len(a) == 2 * (2 * 3 + 2 * 7)
    # the ranks trained on different halves of every batch, yet DDP averaged their gradients: same weights
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert any(np.abs(a[k]).max() > 0 for k in a if "lora_B" in k)  # and they did train
    lora = read_manifest(out).params["lora"]
    # 2 processes x micro-batches of 2 x 2 accumulated = 8 frames a step (the first step accumulates without sync)
    assert lora["processes"] == 2 and lora["accumulation"] == 2 and lora["effective_batch_size"] == 8
    assert lora["total_steps"] == 2
    assert [m for _, m in seen if "step 2/2" in m] and seen[-1][0] == 1.0
    saved = load_file(str(out / "adapter" / "adapter_model.safetensors"))
    assert len(saved) == len(a)
    assert load_artifact(out).predict(images[:2]).shape == (2, len(CLASSES))


def test_bad_arguments_fail_before_any_process_starts(tmp_path: Path) -> None:
    images, labels = frames(4)
    with pytest.raises(VLMError, match="does not exist"):
        launch_data_parallel(LabelledFrames(images, labels, None, CLASSES, MAPPING), tmp_path / "x", nproc=2,
                             model_path=str(tmp_path / "missing"), max_steps=1, image_size=56)
    with pytest.raises(VLMError, match="nproc must be at least 1"):
        launch_data_parallel(LabelledFrames(images, labels, None, CLASSES, MAPPING), tmp_path / "x", nproc=0)
    assert not (tmp_path / "x").exists()


def test_worker_reports_errors_and_cancel_through_the_job_folder(tiny_model: Path, tmp_path: Path) -> None:
    from classifiers.vlm.distributed import main, write_job

    images, labels = frames(4)
    bad = tmp_path / "bad"
    bad.mkdir()
    write_job(bad, LabelledFrames(images, labels, None, CLASSES, MAPPING), tmp_path / "x", str(tiny_model),
              {"max_steps": 1, "image_size": 56, "max_seq_length": 10})
    assert main([str(bad)]) == 2
    assert "more than max_seq_length=10" in (bad / "error.txt").read_text()
    stop = tmp_path / "stop"
    stop.mkdir()
    write_job(stop, LabelledFrames(images, labels, None, CLASSES, MAPPING), tmp_path / "y", str(tiny_model),
              {"max_steps": 1, "image_size": 56, "evaluate_train": False})
    (stop / "stop").touch()  # the parent asked to stop
    assert main([str(stop)]) == 3 and (stop / "cancelled").exists()
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
