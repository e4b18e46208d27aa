"""LoRA fine-tuning on the tiny model: applied ranks, learning, the lora-vlm artifact, merge, cancel, resume."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from classifiers.artifact import load_artifact, read_manifest
from classifiers.data import LabelledFrames
from classifiers.vlm.errors import Cancelled, VLMError
from classifiers.vlm.lora import LoraParams, applied_ranks, export_merged, lora_config, train_lora
from tests.support.vlm import CLASSES, MAPPING, frames

# Small, fast settings; the paper's defaults (lr 2e-5, batch 32, 12 epochs) need far more steps than a test has.
FAST = {"image_size": 56, "micro_batch_size": 4, "batch_size": 4, "lr": 5e-3}


@pytest.fixture(scope="module")
def trained(tiny_model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    images, labels = frames(18, seed=3)
    split = ["train"] * 12 + ["test"] * 6
    out = tmp_path_factory.mktemp("lora") / "lora"
    messages: list[str] = []
    train_lora(LabelledFrames(images, labels, split, CLASSES, MAPPING), out, model_path=tiny_model, epochs=20,
               snapshot={"id": 3, "hash": "h"}, export_merged=True, progress=lambda f, m: messages.append(m), **FAST)
    assert any("step 60/60" in m for m in messages)
    return out


def test_paper_ranks_are_applied_to_language_and_vision_layers(tiny_vlm) -> None:
    from peft import get_peft_model
    from transformers import AutoModelForImageTextToText

    model = AutoModelForImageTextToText.from_pretrained(tiny_vlm.ref.path)
    peft_model = get_peft_model(model, lora_config(LoraParams()))
    ranks = applied_ranks(peft_model)
    vision = {n: r for n, r in ranks.items() if ".visual." in n}
    language = {n: r for n, r in ranks.items() if ".language_model." in n}
    assert len(vision) + len(language) == len(ranks)
    # 2 vision blocks x gate/up/down, 2 decoder layers x q/k/v/o/gate/up/down
    assert len(vision) == 2 * 3 and len(language) == 2 * 7
    assert set(vision.values()) == {(8, 16.0)} and set(language.values()) == {(16, 32.0)}
    for name, module in peft_model.named_modules():
        if name in vision:
            assert module.lora_A["default"].weight.shape[0] == 8 and module.lora_dropout["default"].p == 0.05
        elif name in language:
            assert module.lora_A["default"].weight.shape[0] == 16 and module.scaling["default"] == 2.0


def test_training_lowers_the_loss_and_raises_training_accuracy(trained: Path) -> None:
    manifest = read_manifest(trained)
    m = manifest.metrics
    losses = [h["loss"] for h in m["history"]]
    assert len(losses) == 60
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5])
    assert m["train_accuracy"] >= 0.75 and m["train_accuracy"] > m["train_accuracy_before"]
    assert m["ranks"]["vision"] == [[8, 16.0]] and m["ranks"]["language"] == [[16, 32.0]]
    assert m["test"]["n"] == 6 and m["latency"]["runs"] == 6 and m["held_out_split"] == "test"
    lora = manifest.params["lora"]
    assert lora["rank"] == 16 and lora["vision_rank"] == 8 and lora["quantization_used"] == "none"
    assert lora["effective_batch_size"] == 4 and lora["total_steps"] == 60 and lora["warmup_steps"] == 2
    assert manifest.params["model"]["model_type"] == "qwen2_5_vl" and manifest.snapshot == {"id": 3, "hash": "h"}
    assert (trained / "adapter" / "adapter_model.safetensors").is_file()


def test_artifact_loads_through_the_registry_and_predicts(trained: Path) -> None:
    clf = load_artifact(trained)
    assert type(clf).__name__ == "LoraClassifier" and clf.classes == CLASSES
    images, labels = frames(18, seed=3)
    probs = clf.predict(images[:12])
    assert probs.shape == (12, 6) and np.allclose(probs.sum(1), 1.0, atol=1e-6)
    accuracy = float((probs.argmax(1) == labels[:12]).mean())
    assert accuracy == pytest.approx(read_manifest(trained).metrics["train_accuracy"])


def test_adapter_save_load_merge_gives_identical_logits(trained: Path, tiny_model: Path, tmp_path: Path) -> None:
    from classifiers.vlm.loading import load_vlm
    from classifiers.vlm.lora import LoraClassifier
    from classifiers.vlm.prompt import PromptSpec

    images, _ = frames(6, seed=9)
    adapter = load_artifact(trained).logits(images)
    merged_in_memory = load_artifact(trained, merge=True).logits(images)
    merged_folder = load_artifact(trained, use_merged=True).logits(images)
    exported = export_merged(trained, tmp_path / "merged")
    spec = PromptSpec.from_dict(json.loads((trained / "prompt.json").read_text()))
    from_export = LoraClassifier(spec, load_vlm(exported, image_size=56), 56).logits(images)
    for other in (merged_in_memory, merged_folder, from_export):
        assert np.allclose(adapter, other, atol=1e-4), np.abs(adapter - other).max()
    base = LoraClassifier(spec, load_vlm(tiny_model, image_size=56), 56).logits(images)
    assert np.abs(base - adapter).max() > 0.1  # the adapter really changes the model


def test_cancel_leaves_nothing_and_a_rerun_resumes(tiny_model: Path, tmp_path: Path) -> None:
    from safetensors.numpy import load_file

    images, labels = frames(12, seed=4)
    kw = {"model_path": tiny_model, "max_steps": 6, "micro_batch_size": 2, "batch_size": 2, "image_size": 56,
          "lr": 5e-3, "evaluate_train": False}
    straight = train_lora(LabelledFrames(images, labels, None, CLASSES, MAPPING), tmp_path / "straight", **kw)

    ckpt, out = tmp_path / "ckpt", tmp_path / "resumed"
    seen: list[str] = []

    def progress(fraction: float, message: str) -> None:
        seen.append(message)

    with pytest.raises(Cancelled):
        train_lora(LabelledFrames(images, labels, None, CLASSES, MAPPING),
                   out, checkpoint_dir=ckpt, checkpoint_every=2,
                   progress=progress, should_stop=lambda: any("step 3/6" in m for m in seen), **kw)
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".resumed")]
    assert json.loads((ckpt / "last" / "state.json").read_text())["step"] == 2
    seen.clear()
    train_lora(LabelledFrames(images, labels, None, CLASSES, MAPPING),
               out, checkpoint_dir=ckpt, checkpoint_every=2,
               progress=progress, **kw)
    assert any("resumed from the checkpoint at step 2/6" in m for m in seen)
    assert not any("step 1/6" in m or "step 2/6 loss" in m for m in seen)  # steps 1-2 were not run again
    assert not (ckpt / "last").exists()  # a finished run drops its resume state
    a = load_file(str(straight / "adapter" / "adapter_model.safetensors"))
    b = load_file(str(out / "adapter" / "adapter_model.safetensors"))
    assert a.keys() == b.keys()
    assert max(float(np.abs(a[k] - b[k]).max()) for k in a) < 1e-6  # same updates as the uninterrupted run
    history = read_manifest(out).metrics["history"]
    assert [h["step"] for h in history] == [1, 2, 3, 4, 5, 6]


def test_a_checkpoint_of_another_run_is_refused(tiny_model: Path, tmp_path: Path) -> None:
    images, labels = frames(6, seed=4)
    kw = {"model_path": tiny_model, "micro_batch_size": 2, "batch_size": 2, "image_size": 56,
          "evaluate_train": False, "checkpoint_dir": tmp_path / "ckpt", "checkpoint_every": 1}
    with pytest.raises(Cancelled):
        train_lora(LabelledFrames(images, labels, None, CLASSES, MAPPING), tmp_path / "a", max_steps=3,
                   progress=lambda f, m: None, should_stop=iter([False, False, True]).__next__, **kw)
    with pytest.raises(VLMError, match="belongs to a different run"):
        train_lora(LabelledFrames(images, labels, None, CLASSES, MAPPING),
                   tmp_path / "b", max_steps=3, lr=1e-3, **kw)


def test_quantization_on_cpu_runs_unquantised_and_says_so(tiny_model: Path, tmp_path: Path) -> None:
    images, labels = frames(4)
    seen: list[str] = []
    out = train_lora(LabelledFrames(images, labels, None, CLASSES, MAPPING),
                     tmp_path / "q", model_path=tiny_model,
                     quantization="nf4", max_steps=1, micro_batch_size=4, batch_size=4, image_size=56,
                     evaluate_train=False, progress=lambda f, m: seen.append(m))
    manifest = read_manifest(out)
    assert manifest.params["lora"]["quantization"] == "nf4"
    assert manifest.params["lora"]["quantization_used"] == "none"
    assert any("unquantised" in m for m in seen) and "unquantised" in manifest.metrics["notes"][0]


def test_soft_targets_train_too(tiny_model: Path, tmp_path: Path) -> None:
    images, labels = frames(6)
    soft = np.full((6, 6), 0.02)
    soft[np.arange(6), labels] = 0.9  # vote distributions: mostly the frame's class
    out = train_lora(LabelledFrames(images, soft, None, CLASSES, MAPPING),
                     tmp_path / "soft", model_path=tiny_model, max_steps=2,
                     micro_batch_size=6, batch_size=6, image_size=56, lr=5e-3)
    m = read_manifest(out).metrics
    assert len(m["history"]) == 2 and all(np.isfinite(h["loss"]) for h in m["history"])
    # the loss of a soft target is its cross-entropy, at least the target's entropy
    entropy = float(-(soft / soft.sum(1, keepdims=True) * np.log(soft / soft.sum(1, keepdims=True))).sum(1).mean())
    assert m["history"][0]["loss"] > entropy


def test_bad_training_input_is_named(tiny_model: Path, tmp_path: Path) -> None:
    images, labels = frames(4)
    out = tmp_path / "x"
    with pytest.raises(VLMError, match="more than max_seq_length=20"):
        train_lora(LabelledFrames(images, labels, None, CLASSES, MAPPING),
                   out, model_path=tiny_model, max_seq_length=20,
                   image_size=56)
    with pytest.raises(VLMError, match="no frame is in the 'train' split"):
        train_lora(LabelledFrames(images, labels, ["test"] * 4, CLASSES, MAPPING), out, model_path=tiny_model)
    with pytest.raises(VLMError, match="unknown parameters \\['epoch'\\]"):
        train_lora(LabelledFrames(images, labels, None, CLASSES, MAPPING),
                   out, model_path=tiny_model, epoch=3)
    with pytest.raises(VLMError, match="does not exist"):
        train_lora(LabelledFrames(images, labels, None, CLASSES, MAPPING),
                   out, model_path=tmp_path / "missing")
    with pytest.raises(VLMError, match="class indices must be integers"):
        train_lora(LabelledFrames(images, labels + 10, None, CLASSES, MAPPING), out, model_path=tiny_model)
    assert not out.exists()


def test_checkpointing_switches_on_and_off_without_deprecated_calls(tiny_model: Path) -> None:
    """Activation checkpointing through transformers 5's names (the gradient_* aliases warn, and go in v6)."""
    import warnings

    from transformers import AutoModelForImageTextToText

    from classifiers.vlm.lora import _checkpointing

    model = AutoModelForImageTextToText.from_pretrained(str(tiny_model))
    model.train()
    with warnings.catch_warnings():
        warnings.simplefilter("error", FutureWarning)
        _checkpointing(model, True, {"use_reentrant": False})
        assert model.is_activation_checkpointing
        _checkpointing(model, False)
        assert not model.is_activation_checkpointing


def test_run_settings_come_from_the_run_and_its_overrides() -> None:
    """Keyword overrides set fields of LoraRun and of its LoraParams; given params and overrides combine."""
    from classifiers.vlm.lora import LoraRun

    base = LoraRun(model_path="/m", checkpoint_every=7, params=LoraParams(epochs=2, lr=1e-3))
    run = LoraRun.build(base, {"epochs": 3, "export_merged": True})
    assert run.params.epochs == 3 and run.params.lr == 1e-3 and run.export_merged and run.checkpoint_every == 7
    assert base.params.epochs == 2 and not base.export_merged  # the given run is left as it was
    run = LoraRun.build(None, {"params": LoraParams(rank=4), "alpha": 8, "device": "cpu"})
    assert (run.params.rank, run.params.alpha, run.device) == (4, 8, "cpu")
    assert LoraRun.build(None, {"params": None}).params == LoraParams()
    with pytest.raises(VLMError, match="params.epochs: input should be greater than or equal to 1"):
        LoraRun.build(base, {"epochs": 0})
