"""The classifier kinds' params are the trainers' own models (classifiers.params.TrainParams,
classifiers.vlm.params.LoraParams): each trainer field is a job field declared once, checked once, listed in the
kind's schema, filled the same way by the CLI; jobs stored (or requests sent) with the older `train` / `lora`
objects still validate to the same trainer parameters."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from typer.testing import CliRunner

from app.jobs.kinds import get_kind
from app.jobs.kinds.classifiers import (
    CnnTraining,
    LoraTraining,
    ResnetTraining,
    SnapshotTraining,
    VlmTraining,
)
from app.jobs.registry import check_params, web_schema
from app.services.errors import Invalid
from classifiers.params import TrainParams
from classifiers.vlm.params import LoraParams

SNAP = {"project": "toy", "snapshot": "snap-0123456789abcdef", "mapping": {"I": "1:euler:ode:none"},
        "labels": "soft", "seed": 0, "snapshot_hash": "ab" * 32, "mapping_preset": None}


def _settings(tmp_path: Path) -> Any:
    return SimpleNamespace(data_dir=tmp_path / "data")  # all that resolving a weights file name needs


def test_each_trainer_field_is_declared_once_in_the_library() -> None:
    """The job models add their own fields only; where one names a trainer field again it is on purpose."""
    assert set(CnnTraining.__annotations__) & set(TrainParams.model_fields) == {"pretrained_weights"}  # web: hidden
    assert set(ResnetTraining.__annotations__) & set(TrainParams.model_fields) == {"pretrained_weights"}  # a name
    assert not set(LoraTraining.__annotations__) & set(LoraParams.model_fields)
    assert not set(VlmTraining.__annotations__) & set(LoraParams.model_fields)
    # the one clash between the bases, seed, has the same default and bounds on both sides
    assert set(SnapshotTraining.model_fields) & set(LoraParams.model_fields) == {"seed"}
    seeds = [repr(m.model_fields["seed"]) for m in (LoraTraining, SnapshotTraining, LoraParams)]
    assert seeds[0] == seeds[1] == seeds[2]


@pytest.mark.parametrize(("kind", "trainer", "hidden", "box"), [
    ("train-cnn", TrainParams, {"pretrained_weights"}, "train"),
    ("train-resnet18", TrainParams, set(), "train"),
    ("lora-vlm", LoraParams, set(), "lora"),
])
def test_the_schema_lists_every_trainer_field_once(kind: str, trainer: type, hidden: set[str], box: str) -> None:
    config = get_kind(kind).config
    props = web_schema(config)["properties"]
    assert set(trainer.model_fields) - hidden <= set(props)
    assert box not in props and "train_params" not in props  # no free-form object of "the rest" any more
    assert not hidden & set(props)
    # the form shows the main fields and folds the rest away; the trainer's bounds are the schema's bounds
    advanced = {name for name, p in props.items() if p.get("form") == "advanced"}
    assert "epochs" in props and "epochs" not in advanced
    assert ("latency_runs" if trainer is TrainParams else "rank") in advanced
    lr = props["lr"]
    assert lr["exclusiveMinimum"] == 0 and lr["maximum"] == trainer.model_fields["lr"].metadata[1].le


def test_job_defaults_are_todays_trainer_defaults(tmp_path: Path) -> None:
    cnn = CnnTraining(project="toy")
    assert cnn.trainer_params(_settings(tmp_path)) == TrainParams()
    assert (cnn.epochs, cnn.patience, cnn.batch_size, cnn.lr, cnn.image_size) == (100, 15, 64, 1e-3, None)
    assert (cnn.data_efficiency, cnn.noise_robustness, cnn.seed, cnn.labels) == (None, None, 0, "soft")
    lora = LoraTraining(project="toy")
    assert lora.trainer_params() == LoraParams()
    assert (lora.epochs, lora.lr, lora.batch_size, lora.micro_batch_size) == (12, 2e-5, 32, 4)
    assert (lora.image_size, lora.precision, lora.quantization, lora.seed) == (224, "auto", "none", 0)
    assert (lora.checkpoint_every, lora.export_merged, lora.queue) == (50, False, "auto")
    few = get_kind("fewshot-vlm").config(project="toy")
    assert (few.image_size, few.precision, few.shots, few.study_shots) == (224, "auto", 3, None)  # type: ignore[attr-defined]


def test_the_job_hands_the_trainer_its_fields(tmp_path: Path) -> None:
    job = check_params(get_kind("train-resnet18"), {"project": "toy", "preset": "paper", "class_weighting": False,
                                                   "epochs": 3, "pretrained_weights": "w.pth"})
    p = job.trainer_params(_settings(tmp_path))  # type: ignore[attr-defined]
    assert (p.preset, p.balanced_sampling, p.class_weighting, p.epochs) == ("paper", True, False, 3)
    assert p.pretrained_weights == str(tmp_path / "data" / "models" / "w.pth")
    lora = check_params(get_kind("lora-vlm"), {"project": "toy", "rank": 4, "seed": 7, "lr_scheduler": "cosine"})
    assert lora.trainer_params() == LoraParams(rank=4, seed=7, lr_scheduler="cosine")  # type: ignore[attr-defined]


@pytest.mark.parametrize(("kind", "params", "message"), [
    ("lora-vlm", {"rank": 0}, "params.rank: must be at least 1, got 0"),
    ("lora-vlm", {"lr_scheduler": "warp"}, "params.lr_scheduler: must be one of 'linear'"),
    ("lora-vlm", {"ranks": 4}, "params: unknown parameter(s) ranks for lora-vlm"),
    ("lora-vlm", {"lora": {"rank": 4}, "rank": 8}, "params.rank: given twice: on its own and in params.lora"),
    ("lora-vlm", {"lora": {"model_path": "/etc"}}, "params.lora: unknown trainer parameter(s) ['model_path']"),
    ("lora-vlm", {"lora": {"rank": "x"}}, "params.rank: must be an integer, got 'x'"),
    ("train-cnn", {"monitor": "loss"}, "params.monitor: must be one of 'val_loss'"),
    ("train-cnn", {"train": {"augmnt": False}}, "params.train: unknown trainer parameter(s) ['augmnt']"),
])
def test_a_bad_trainer_field_is_refused_naming_it(kind: str, params: dict[str, Any], message: str) -> None:
    with pytest.raises(Invalid) as info:
        check_params(get_kind(kind), {"project": "toy", **params})
    assert message in info.value.message


def test_an_older_stored_cnn_job_still_validates_to_the_same_trainer_params(tmp_path: Path) -> None:
    """As the version with `train` and the checked `train_params` stored a train-resnet18 job (top level: the
    main options; `train_params`: what the trainer got, its weights file resolved to a path)."""
    asked = {"preset": "paper", "class_weighting": False, "latency_runs": 5}
    main = {"epochs": 3, "patience": 15, "batch_size": 64, "lr": 1e-3, "image_size": 32, "data_efficiency": False,
            "noise_robustness": [0.0, 0.1]}
    stored = {**SNAP, **main, "pretrained_weights": "w.pth", "train": asked,
              "train_params": {**main, "data_efficiency": None, **asked, "pretrained_weights": "/old/models/w.pth"}}
    job = get_kind("train-resnet18").load(stored)
    then = TrainParams.from_mapping({**stored["train_params"], "pretrained_weights": str(tmp_path / "data" /
                                                                                          "models" / "w.pth")})
    assert job.trainer_params(_settings(tmp_path)) == then  # type: ignore[attr-defined]
    assert (then.class_weighting, then.latency_runs, then.noise_robustness) == (False, 5, [0.0, 0.1])
    # stored again as the model's JSON, it loads to the same job
    assert get_kind("train-resnet18").load(job.model_dump(mode="json")) == job


def test_an_even_older_job_with_only_train_validates_too(tmp_path: Path) -> None:
    stored = {**SNAP, "epochs": 3, "data_efficiency": True, "train": {"augment": False}}
    job = get_kind("train-cnn").load(stored)
    assert job.trainer_params(_settings(tmp_path)) == TrainParams.from_mapping(  # type: ignore[attr-defined]
        {"epochs": 3, "data_efficiency": True, "augment": False})


def test_an_older_stored_lora_job_still_validates(tmp_path: Path) -> None:
    stored = {**SNAP, "model": "tiny", "model_path": None, "queue": "cpu", "image_size": 56, "precision": "auto",
              "meanings": {}, "epochs": 1, "lr": 5e-3, "batch_size": 4, "micro_batch_size": 2, "max_steps": 3,
              "quantization": "nf4", "checkpoint_every": 50, "export_merged": False, "lora": {"rank": 4, "alpha": 8}}
    job = get_kind("lora-vlm").load(stored)
    assert job.trainer_params() == LoraParams(  # type: ignore[attr-defined]
        rank=4, alpha=8, epochs=1, lr=5e-3, batch_size=4, micro_batch_size=2, max_steps=3, quantization="nf4",
        image_size=56, precision="auto", seed=0)


def test_the_cli_lists_the_parameters_and_refuses_a_bad_one(tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    import app.cli.commands_jobs  # noqa: F401
    from app.cli.groups import root
    from app.core.config import reset_settings_cache

    res = CliRunner().invoke(root, ["train", "cnn", "--list-params"])
    assert res.exit_code == 0, res.output
    rows = {line.split()[0]: line for line in res.output.splitlines()}
    assert set(TrainParams.model_fields) - {"pretrained_weights"} <= set(rows)
    assert json.loads(rows["latency_runs"].split()[1]) == 200
    res = CliRunner().invoke(root, ["train", "--help"])
    assert res.exit_code == 0
    res = CliRunner().invoke(root, ["train", "cnn", "--help"])
    assert "--list-params" in res.output
    monkeypatch.setenv("DASIP_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.delenv("DASIP_DATABASE_URL", raising=False)
    reset_settings_cache()
    try:
        res = CliRunner().invoke(root, ["train", "lora", "--project", "p", "-p", "rank=0"])
    finally:
        reset_settings_cache()
    assert res.exit_code != 0 and "params.rank: must be at least 1, got 0" in str(res.exception)
