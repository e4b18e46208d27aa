"""The fewshot-vlm artifact: exemplars, prompt and model reference; loads through classifiers.artifact."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from classifiers.artifact import ArtifactError, load_artifact, read_manifest
from classifiers.data import LabelledFrames
from classifiers.vlm.errors import Cancelled, VLMError
from classifiers.vlm.fewshot import build_fewshot
from tests.support.vlm import CLASSES, MAPPING, frames


@pytest.fixture(scope="module")
def fewshot_artifact(tiny_model: Path, tiny_vlm, tmp_path_factory: pytest.TempPathFactory) -> Path:
    images, labels = frames(30, seed=1)
    labels = labels.copy()
    labels[labels == 3] = 0  # no frame of S: the prompt must say so
    split = np.array(["train"] * 24 + ["test"] * 6)
    episodes = np.arange(30) // 5
    agreement = np.linspace(0.5, 1.0, 30)
    out = tmp_path_factory.mktemp("fewshot") / "fs"
    seen: list[float] = []
    build_fewshot(LabelledFrames(images, labels, split, CLASSES, MAPPING, agreement=agreement, episodes=episodes),
                  out, shots=2,
                  vlm=tiny_vlm, snapshot={"id": 7, "hash": "abc"}, study_shots=(1, 2, 3),
                  progress=lambda f, m: seen.append(f))
    assert seen and seen[-1] == 1.0 and all(0 <= f <= 1 for f in seen)
    return out


def test_artifact_holds_prompt_exemplars_and_model_ref(fewshot_artifact: Path, tiny_model: Path) -> None:
    from classifiers.vlm.loading import check_model_source

    manifest = read_manifest(fewshot_artifact)
    assert manifest.kind == "fewshot-vlm" and manifest.classes == CLASSES and manifest.mapping == MAPPING
    assert manifest.snapshot == {"id": 7, "hash": "abc"}
    assert manifest.params["model"] == check_model_source(tiny_model).to_dict()
    records = json.loads((fewshot_artifact / "exemplars.json").read_text())
    by_label = {c: [r for r in records if r["label"] == c] for c in CLASSES}
    assert {c: len(v) for c, v in by_label.items()} == {"I": 2, "N": 2, "G": 2, "S": 0, "C": 2, "E": 2}
    assert all(r["index"] < 24 for r in records)  # exemplars come from the training split only
    for rs in by_label.values():  # highest agreement first, different episodes
        assert [r["agreement"] for r in rs] == sorted((r["agreement"] for r in rs), reverse=True)
        assert len({r["episode"] for r in rs}) == len(rs)
    images, _ = frames(30, seed=1)
    from PIL import Image

    from classifiers.vlm.prompt import resize

    first = records[0]
    saved = np.asarray(Image.open(fewshot_artifact / first["file"]))
    assert np.array_equal(saved, resize(images[first["index"]], 224))  # lossless PNG of the resized frame
    prompt = json.loads((fewshot_artifact / "prompt.json").read_text())
    assert "closest to what you see" in prompt["rendered"] and prompt["rendered"].count("<image>") == 11
    assert "Label S (stochastic exploration): no sample image." in prompt["rendered"]


def test_metrics_have_held_out_accuracy_confusion_latency_and_the_shots_study(fewshot_artifact: Path) -> None:
    metrics = read_manifest(fewshot_artifact).metrics
    held = metrics["test"]
    assert metrics["held_out_split"] == "test" and held["n"] == 6
    assert 0.0 <= held["accuracy"] <= 1.0
    cm = held["confusion_matrix"]
    assert np.asarray(cm["matrix"]).sum() == 6 and cm["labels"] == CLASSES
    assert json.loads((fewshot_artifact / "confusion_matrix.json").read_text()) == cm
    assert (fewshot_artifact / "confusion_matrix.png").read_bytes()[:4] == b"\x89PNG"
    assert metrics["latency"]["runs"] == 6 and metrics["latency"]["median_ms"] > 0
    assert set(held["per_class"]) == set(CLASSES)
    assert metrics["baseline"]["label"] == "I"  # S frames were relabelled I: the most common training label
    assert [s["shots"] for s in metrics["shots_study"]] == [1, 2, 3]
    assert all(s["n"] == 6 and s["latency"]["runs"] == 6 for s in metrics["shots_study"])


def test_loads_through_the_artifact_registry_and_predicts(fewshot_artifact: Path, tiny_vlm) -> None:
    clf = load_artifact(fewshot_artifact)
    assert type(clf).__name__ == "FewShotClassifier" and clf.classes == CLASSES
    images, _ = frames(3, seed=5)
    probs = clf.predict(images)
    assert probs.shape == (3, len(CLASSES)) and np.allclose(probs.sum(1), 1.0, atol=1e-6)
    # same model, same prompt: the same numbers as the classifier built in memory
    again = load_artifact(fewshot_artifact, vlm=tiny_vlm).predict(images)
    assert np.allclose(again, probs, atol=1e-5)


def test_a_different_model_is_refused(fewshot_artifact: Path, tiny_model: Path, tmp_path: Path) -> None:
    from classifiers.vlm.tiny import build_tiny_qwen25vl

    other = build_tiny_qwen25vl(tmp_path / "other", seed=1)
    cfg = json.loads((other / "config.json").read_text())
    cfg["text_config"]["rms_norm_eps"] = 1e-3  # a different config -> a different hash
    (other / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ArtifactError, match="not the one this artifact was made with"):
        load_artifact(fewshot_artifact, model_path=other)
    assert load_artifact(fewshot_artifact, model_path=other, check_hash=False).classes == CLASSES
    moved = tmp_path / "moved"
    shutil.copytree(fewshot_artifact, moved)
    (moved / "exemplars" / "00_0.png").write_bytes(b"damaged")
    with pytest.raises(ArtifactError, match="damaged"):
        load_artifact(moved)


def test_cancel_leaves_nothing_and_bad_input_is_named(tiny_vlm, tmp_path: Path) -> None:
    images, labels = frames(12)
    split = ["train"] * 8 + ["test"] * 4
    out = tmp_path / "fs"
    with pytest.raises(Cancelled):
        build_fewshot(LabelledFrames(images, labels, split, CLASSES, MAPPING),
                      out, vlm=tiny_vlm, should_stop=lambda: True)
    assert not out.exists() and list(tmp_path.iterdir()) == []
    with pytest.raises(VLMError, match="images\\[2\\]: expected an RGB uint8"):
        bad = [*images[:2], images[2].astype(np.float32), *images[3:]]
        build_fewshot(LabelledFrames(bad, labels, split, CLASSES, MAPPING), out, vlm=tiny_vlm)
    with pytest.raises(VLMError, match="split: values must be"):
        build_fewshot(LabelledFrames(images, labels, ["training"] * 12, CLASSES, MAPPING), out, vlm=tiny_vlm)
    with pytest.raises(VLMError, match="mapping: no triple"):
        build_fewshot(LabelledFrames(images, labels, split, CLASSES, {"I": "10:euler:ode:none"}),
                      out, vlm=tiny_vlm)
