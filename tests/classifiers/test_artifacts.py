"""Artifact round trips and the errors a damaged or foreign artifact gives."""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from classifiers.artifact import (
    MANIFEST,
    ArtifactError,
    Manifest,
    load_artifact,
    read_manifest,
    sha256_file,
    update_mapping,
    write_artifact,
    zip_artifact,
)
from classifiers.cnn import CNNClassifier
from tests.support.classifiers import CLASSES, MAPPING


@pytest.fixture()
def copy(trained: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(trained, tmp_path / "copy"))


def _rewrite_manifest(folder: Path, **change: object) -> None:
    data = json.loads((folder / MANIFEST).read_text())
    data.update(change)
    (folder / MANIFEST).write_text(json.dumps(data))


def test_loaded_artifact_reproduces_the_stored_test_predictions(trained: Path,
                                                                data: tuple[np.ndarray, ...]) -> None:
    images, _, split = data
    clf = load_artifact(trained)
    assert isinstance(clf, CNNClassifier)
    assert clf.classes == CLASSES and clf.mapping == MAPPING
    stored = json.loads((trained / "predictions.json").read_text())
    assert stored["index"] == np.flatnonzero(split == "test").tolist()
    probs = clf.predict(images[stored["index"]])
    assert probs.dtype == np.float32
    assert np.array_equal(probs, np.asarray(stored["probs"], dtype=np.float32))
    acc = float((probs.argmax(1) == np.asarray(stored["given"])).mean())
    assert acc == pytest.approx(read_manifest(trained).metrics["test"]["accuracy"])


def test_zip_round_trip_gives_identical_predictions(trained: Path, tmp_path: Path,
                                                    data: tuple[np.ndarray, ...]) -> None:
    images = data[0][:32]
    z = zip_artifact(trained, tmp_path / "exports" / "model.zip")
    with zipfile.ZipFile(z) as zf:
        names = set(zf.namelist())
        assert {f"cnn/{MANIFEST}", "cnn/model.safetensors", "cnn/confusion_matrix.png",
                "cnn/confusion_matrix.json"} <= names
        zf.extractall(tmp_path / "unzipped")
    again = load_artifact(tmp_path / "unzipped" / "cnn")
    assert np.array_equal(again.predict(images), load_artifact(trained).predict(images))
    assert [p.name for p in (tmp_path / "exports").iterdir()] == ["model.zip"]


def test_predict_accepts_lists_of_differently_sized_frames(trained: Path) -> None:
    clf = load_artifact(trained)
    rng = np.random.default_rng(0)
    small = rng.integers(0, 256, (16, 16, 3)).astype(np.uint8)
    wide = rng.integers(0, 256, (40, 64, 3)).astype(np.uint8)
    probs = clf.predict([small, wide])
    assert probs.shape == (2, 4) and np.allclose(probs.sum(1), 1.0, atol=1e-5)
    assert np.allclose(probs[1], clf.predict(wide[None])[0], atol=1e-6)
    with pytest.raises(ValueError, match=r"image 1: expected shape \(H, W, 3\)"):
        clf.predict([small, wide[..., :2]])
    with pytest.raises(ValueError, match="expected uint8"):
        clf.predict(np.zeros((1, 16, 16, 3), np.float32))


def test_damaged_weights_are_caught(copy: Path) -> None:
    raw = bytearray((copy / "model.safetensors").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (copy / "model.safetensors").write_bytes(bytes(raw))
    with pytest.raises(ArtifactError, match=r"'model.safetensors' is damaged"):
        load_artifact(copy)


def test_unreadable_weights_with_a_matching_hash_are_caught(copy: Path) -> None:
    (copy / "model.safetensors").write_bytes(b"not safetensors at all")
    _rewrite_manifest(copy, files={**read_manifest(copy, verify=False).files,
                                   "model.safetensors": sha256_file(copy / "model.safetensors")})
    with pytest.raises(ArtifactError, match="model.safetensors is not readable safetensors"):
        load_artifact(copy)


def test_weights_that_do_not_fit_the_classes_are_caught(copy: Path) -> None:
    m = read_manifest(copy, verify=False)
    _rewrite_manifest(copy, classes=[*CLASSES, "C"], mapping={**MAPPING, "C": "100:heun:sde:tweedie"},
                      params={**m.params, "model": {**m.params["model"], "n_classes": 5}})
    with pytest.raises(ArtifactError, match="does not fit the cnn network"):
        load_artifact(copy)


def test_missing_file_is_caught(copy: Path) -> None:
    (copy / "confusion_matrix.png").unlink()
    with pytest.raises(ArtifactError, match="'confusion_matrix.png' named in the manifest is missing"):
        load_artifact(copy)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"format": "something-else"}, "not a DASIP classifier artifact"),
        ({"format_version": 99}, "format_version 99 is not supported"),
        ({"kind": "svm"}, "unknown artifact kind 'svm'"),
        ({"classes": []}, "'classes' must be a non-empty list"),
        ({"mapping": {"I": "1:euler:ode"}}, "mapping has no triple for classes"),
        ({"preprocessing": {"image_size": "big"}}, "preprocessing: bad or missing field"),
        ({"env": ["pusht"]}, "'env' must be a task name string"),
    ],
)
def test_manifest_of_the_wrong_format_is_caught(copy: Path, change: dict[str, object], message: str) -> None:
    _rewrite_manifest(copy, **change)
    with pytest.raises(ArtifactError, match=message):
        load_artifact(copy)


def test_manifest_that_is_not_json_is_caught(copy: Path) -> None:
    (copy / MANIFEST).write_text("{ half")
    with pytest.raises(ArtifactError, match="manifest is not valid JSON"):
        load_artifact(copy)


def test_foreign_folder_and_missing_folder_are_caught(tmp_path: Path) -> None:
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "a.jpg").write_bytes(b"\xff\xd8")
    with pytest.raises(ArtifactError, match="no manifest.json"):
        load_artifact(tmp_path / "photos")
    with pytest.raises(ArtifactError, match="no such artifact folder"):
        load_artifact(tmp_path / "nothing-here")


def test_update_mapping_versions_the_mapping(copy: Path) -> None:
    new = {**MAPPING, "S": "100:heun:sde:tweedie"}
    m = update_mapping(copy, new, note="more compute for S")
    assert m.mapping_version == 2 and m.mapping["S"] == "100:heun:sde:tweedie"
    again = read_manifest(copy)  # every file still verifies after the rewrite
    assert again.mapping == new and again.mapping_version == 2
    assert again.metrics["mapping_history"][0]["mapping"] == MAPPING
    assert again.metrics["mapping_note"] == "more compute for S"
    assert load_artifact(copy).mapping == new
    with pytest.raises(ArtifactError, match=r"new mapping has no triple for classes \['S'\]"):
        update_mapping(copy, {"I": "1:euler:ode", "N": "1:euler:ode", "G": "1:euler:ode"})
    assert read_manifest(copy).mapping_version == 2


def test_env_comes_from_the_snapshot_survives_rewrites_and_defaults_to_unknown(copy: Path) -> None:
    assert read_manifest(copy).env == ""  # trained on a snapshot reference without a task
    _rewrite_manifest(copy, env="", snapshot={"id": "snap-1", "hash": "abc123", "env": "lift"})
    assert read_manifest(copy).env == "lift"  # older manifests: the snapshot's task fills it in
    _rewrite_manifest(copy, env="pusht")
    assert read_manifest(copy).env == "pusht"  # the manifest's own field wins
    update_mapping(copy, {**MAPPING, "S": "100:heun:sde:tweedie"})
    assert read_manifest(copy).env == "pusht"
    assert Manifest(kind="cnn", classes=["I"], mapping={"I": "1:euler:ode"},
                    snapshot={"env": "pusht"}).to_dict()["env"] == "pusht"


def test_update_mapping_refuses_non_string_triples(copy: Path) -> None:
    with pytest.raises(ArtifactError, match="new mapping must be an object of label -> triple string"):
        update_mapping(copy, {**MAPPING, "S": 50})  # type: ignore[dict-item]
    assert read_manifest(copy).mapping == MAPPING


def test_manifest_naming_a_file_outside_the_artifact_is_caught(copy: Path) -> None:
    (copy.parent / "outside.bin").write_bytes(b"x")
    files = {**read_manifest(copy, verify=False).files, "../outside.bin": sha256_file(copy.parent / "outside.bin")}
    _rewrite_manifest(copy, files=files)
    with pytest.raises(ArtifactError, match="names a file outside the artifact"):
        load_artifact(copy)


def test_zip_refuses_a_damaged_artifact(copy: Path, tmp_path: Path) -> None:
    (copy / "history.json").write_text("{}")
    with pytest.raises(ArtifactError, match="'history.json' is damaged"):
        zip_artifact(copy, tmp_path / "x.zip")
    assert not (tmp_path / "x.zip").exists()


def test_write_artifact_leaves_nothing_when_the_writer_fails(tmp_path: Path) -> None:
    dest = tmp_path / "half"
    with pytest.raises(RuntimeError), write_artifact(dest, Manifest(kind="cnn", classes=["a"], mapping={"a": "1:euler:ode"})) as tmp:
        (tmp / "model.safetensors").write_bytes(b"partial")
        raise RuntimeError("crash while writing")
    assert list(tmp_path.iterdir()) == []
