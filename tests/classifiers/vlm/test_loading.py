"""The model source: the tiny folder loads through the real HF code; broken folders give one clear VLMError."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from classifiers.vlm.errors import VLMError
from classifiers.vlm.loading import (
    cap_pixels,
    check_model_source,
    label_token_ids,
    load_processor,
    pixel_budget,
    resolve_quantization,
    resolve_source,
)
from tests.support.vlm import CLASSES


def test_tiny_folder_loads_through_auto_classes(tiny_model: Path) -> None:
    from transformers import AutoModelForImageTextToText, AutoProcessor

    processor = AutoProcessor.from_pretrained(tiny_model)
    model = AutoModelForImageTextToText.from_pretrained(tiny_model)
    assert type(model).__name__ == "Qwen2_5_VLForConditionalGeneration"
    assert type(processor).__name__ == "Qwen2_5_VLProcessor"
    cfg = model.config
    tok = processor.tokenizer
    assert cfg.image_token_id == tok.convert_tokens_to_ids("<|image_pad|>")
    assert cfg.vision_start_token_id == tok.convert_tokens_to_ids("<|vision_start|>")
    assert cfg.text_config.vocab_size >= len(tok)
    # each label letter (upper and lower case) is one token
    ids = label_token_ids(tok, CLASSES)
    assert len(set(ids)) == len(CLASSES)
    label_token_ids(tok, [c.lower() for c in CLASSES])


def test_check_model_source_records_path_and_hash(tiny_model: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ref = check_model_source(tiny_model)
    assert ref.path == str(tiny_model.resolve()) and ref.model_type == "qwen2_5_vl" and len(ref.config_hash) == 64
    monkeypatch.setenv("DASIP_VLM_PATH", str(tiny_model))
    assert check_model_source(None) == ref  # DASIP_VLM_PATH is the default source


def _copy(tiny_model: Path, tmp_path: Path) -> Path:
    dest = tmp_path / "copy"
    shutil.copytree(tiny_model, dest)
    return dest


def test_missing_folder_and_no_source(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(VLMError, match="does not exist"):
        check_model_source(tmp_path / "nope")
    monkeypatch.delenv("DASIP_VLM_PATH", raising=False)
    with pytest.raises(VLMError, match="DASIP_VLM_PATH"):
        resolve_source(None)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(VLMError, match="HF_HUB_OFFLINE"):
        resolve_source("Qwen/Qwen2.5-VL-7B-Instruct")


@pytest.mark.parametrize(
    ("remove", "message"),
    [
        (["config.json"], "no config.json"),
        (["model.safetensors"], "no model weights"),
        (["tokenizer.json"], "no tokenizer files"),
        (["processor_config.json"], "no image processor config"),
        (["chat_template.jinja"], "no chat template"),
    ],
)
def test_incomplete_folder_names_what_is_missing(tiny_model: Path, tmp_path: Path, remove: list[str],
                                                 message: str) -> None:
    folder = _copy(tiny_model, tmp_path)
    for name in remove:
        (folder / name).unlink()
    with pytest.raises(VLMError, match=message):
        check_model_source(folder)


def test_foreign_architecture_is_refused(tiny_model: Path, tmp_path: Path) -> None:
    folder = _copy(tiny_model, tmp_path)
    cfg = json.loads((folder / "config.json").read_text())
    cfg["model_type"] = "llama"
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(VLMError, match="not a Qwen2.5-VL-compatible"):
        check_model_source(folder)
    (folder / "config.json").write_text("{not json")
    with pytest.raises(VLMError, match="not valid JSON"):
        check_model_source(folder)


def test_labels_must_be_single_tokens(tiny_vlm) -> None:
    with pytest.raises(VLMError, match="'Initial' is .* tokens"):
        label_token_ids(tiny_vlm.processor.tokenizer, ["Initial", "N"])


def test_pixel_budget_is_capped_never_raised(tiny_model: Path, tmp_path: Path) -> None:
    # The tiny folder's budget (56x56) stays as it is.
    assert pixel_budget(load_processor(str(tiny_model)).image_processor) == (56 * 56, 56 * 56)
    # A folder with Qwen2.5-VL-7B's default budget is capped to 224x224: 64 tokens for any larger image.
    folder = _copy(tiny_model, tmp_path)
    cfg_path = folder / "processor_config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["image_processor"]["size"] = {"shortest_edge": 56 * 56, "longest_edge": 28 * 28 * 1280}
    cfg_path.write_text(json.dumps(cfg))
    uncapped = load_processor(str(folder), image_size=10_000)
    assert pixel_budget(uncapped.image_processor)[1] == 28 * 28 * 1280
    processor = load_processor(str(folder), image_size=224)
    assert pixel_budget(processor.image_processor) == (56 * 56, 224 * 224)
    from PIL import Image

    big = Image.fromarray(np.zeros((448, 448, 3), np.uint8))
    grid = processor.image_processor(images=[big], return_tensors="pt")["image_grid_thw"][0].tolist()
    assert grid == [1, 16, 16]  # 16x16 patches of 14 px = 224 px, 64 tokens after the 2x2 merge
    assert cap_pixels(processor.image_processor, 10**9) == (56 * 56, 224 * 224)


def test_quantization_is_gated_on_cuda(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level("WARNING"):
        assert resolve_quantization("nf4", "cpu") == "none"
    assert "unquantised" in caplog.text
    with pytest.raises(VLMError, match="not one of"):
        resolve_quantization("int3", "cpu")
