"""The trainers' parameter models (classifiers.params.TrainParams, classifiers.vlm.params.LoraParams): their
defaults, their one-line errors, the study options, and that declaring them loads no torch."""

from __future__ import annotations

import subprocess
import sys

import pytest

from classifiers.params import PRESETS, TrainingError, TrainParams
from classifiers.vlm.errors import VLMError
from classifiers.vlm.params import LoraParams

# The defaults as they were when the parameters were dataclasses: written out, so a change shows here.
TRAIN_DEFAULTS = {
    "image_size": None, "epochs": 100, "patience": 15, "monitor": "val_loss", "batch_size": 64, "lr": 1e-3,
    "weight_decay": 0.0, "dropout": None, "balanced_sampling": True, "class_weighting": False, "soft_labels": True,
    "prior_correction": False, "augment": True, "flip": True, "rotation": 15.0, "color_jitter": [0.2, 0.2, 0.2, 0.0],
    "equalize": True, "noise_augment": 0.0, "normalize": True, "pretrained_weights": None, "data_efficiency": None,
    "noise_robustness": None, "noise_seed": 42, "committee": 1, "latency_runs": 200, "device": "auto", "check_every": 5,
    "preset": None,
}
LORA_DEFAULTS = {
    "rank": 16, "alpha": 32, "dropout": 0.05, "vision_rank": 8, "vision_alpha": 16,
    "target_modules": ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"], "lr": 2e-5,
    "weight_decay": 0.01, "warmup_ratio": 0.03, "lr_scheduler": "linear", "epochs": 12, "batch_size": 32,
    "micro_batch_size": 4, "max_seq_length": 200, "image_size": 224, "gradient_checkpointing": True,
    "precision": "auto", "quantization": "none", "max_grad_norm": 1.0, "max_steps": None, "seed": 0,
}


def test_defaults_are_unchanged() -> None:
    assert TrainParams().to_dict() == TRAIN_DEFAULTS
    assert TrainParams.from_mapping({}).to_dict() == TRAIN_DEFAULTS
    assert LoraParams().to_dict() == LORA_DEFAULTS


def test_study_options_take_true_false_or_values() -> None:
    paper = TrainParams.from_mapping({"data_efficiency": True, "noise_robustness": True})
    assert paper.data_efficiency == [100, 200, 300, 500, 2000]
    assert paper.noise_robustness == [0.0, 0.05, 0.15, 0.30, 2.0]
    off = TrainParams.from_mapping({"data_efficiency": False, "noise_robustness": False})
    assert off.data_efficiency is None and off.noise_robustness is None
    given = TrainParams.from_mapping({"data_efficiency": (50, 60), "noise_robustness": [0, 1]})
    assert given.data_efficiency == [50, 60] and given.noise_robustness == [0.0, 1.0]
    with pytest.raises(TrainingError, match=r"params.data_efficiency: item 1: must be an integer from 2, got 1"):
        TrainParams.from_mapping({"data_efficiency": [5, 1]})
    with pytest.raises(TrainingError, match="params.noise_robustness: must be true, false or a list"):
        TrainParams.from_mapping({"noise_robustness": "all"})


@pytest.mark.parametrize(("fields", "message"), [
    ({"device": "gpu"}, "params.device: string should match pattern"),
    ({"lr": "0.1"}, "params.lr: input should be a valid number, got '0.1'"),
    ({"color_jitter": [0.1, 0.1, 0.1, 0.9]}, "params.color_jitter: must be .* hue <= 0.5"),
    ({"color_jitter": [0.1, -1, 0.1, 0.1]}, r"params.color_jitter\[1\]: input should be greater than or equal to 0"),
    ({"batch_size": 1}, "params.batch_size: input should be greater than or equal to 2"),
    ({"epochs": 0, "lr": 0}, r"params.epochs: .* \(and 1 more\)"),
])
def test_a_bad_field_is_one_line_naming_it(fields: dict[str, object], message: str) -> None:
    with pytest.raises(TrainingError, match=message):
        TrainParams.from_mapping(fields)
    with pytest.raises(TrainingError, match=message):
        TrainParams(**fields)  # a direct construction says the same


def test_lora_params_refuse_bad_values_as_vlm_errors() -> None:
    with pytest.raises(VLMError, match="params.quantization: input should be 'none', '8bit' or 'nf4'"):
        LoraParams(quantization="4bit")
    with pytest.raises(VLMError, match="params.target_modules: list should have at least 1 item"):
        LoraParams.from_mapping({"target_modules": []})
    with pytest.raises(VLMError, match=r"params: unknown parameter\(s\) \['ranks'\]"):
        LoraParams.from_mapping({"ranks": 4})


def test_an_instance_keeps_its_fields_under_overrides() -> None:
    base = TrainParams.from_mapping({"preset": "paper", "epochs": 7})
    assert TrainParams.from_mapping(base) is base
    again = TrainParams.from_mapping(base, lr=0.01)
    assert (again.epochs, again.lr, again.class_weighting, again.preset) == (7, 0.01, True, "paper")
    assert set(PRESETS["paper"]) <= set(TrainParams.model_fields)


def test_the_parameter_modules_import_no_torch() -> None:
    code = ("import sys, classifiers.params, classifiers.vlm.params; "
            "print(sorted(m for m in ('torch', 'transformers') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
