"""Training behaviour: beats the majority baseline, soft labels, class balancing, cancel, resume."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from classifiers.artifact import ArtifactError, load_artifact, read_manifest
from classifiers.training import (
    CHECKPOINT,
    Cancelled,
    LabelledFrames,
    TrainingError,
    TrainParams,
    class_balance_weights,
    prior_adjustment,
    sample_weights,
    train_classifier,
)
from classifiers.training.augment import augmenter, noisy_batches
from classifiers.training.fit import soft_cross_entropy
from tests.support.classifiers import CLASSES, MAPPING, shapes, splits

FAST = {"augment": False, "latency_runs": 3, "image_size": 16}


def test_cnn_beats_majority_baseline_on_held_out_frames(trained: Path) -> None:
    m = read_manifest(trained)
    test, base = m.metrics["test"], m.metrics["baseline"]
    assert test["n"] == 96
    assert base["label"] == "I"  # the most common class of the training split
    assert test["accuracy"] >= 0.8
    assert test["accuracy"] >= base["accuracy"] + 0.3
    assert m.params["model"] == {"kind": "cnn", "n_classes": 4, "image_size": 32, "dropout": 0.5}
    assert m.snapshot == {"id": "snap-1", "hash": "abc123"}
    assert m.params["data"]["n"] == {"train": 312, "val": 72, "test": 96}


def test_progress_is_monotonic_through_training_and_studies(trained: Path,
                                                            training_progress: list[tuple[float, str]]) -> None:
    fractions = [f for f, _ in training_progress]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == 1.0
    messages = [m for _, m in training_progress]
    assert sum(m.startswith("epoch ") for m in messages) == read_manifest(trained).metrics["training"]["epochs_run"]
    assert any(m.startswith("[40 images] epoch 1/6") for m in messages)
    assert any(m.startswith("[80 images] epoch") for m in messages)
    assert messages[-1].startswith("done: test accuracy")


def test_frames_of_different_sizes_train_and_evaluate(tmp_path: Path) -> None:
    images, labels = shapes(60, seed=4)
    frames = [np.pad(img, ((0, i % 3 * 4), (0, 0), (0, 0))) for i, img in enumerate(images)]
    out = train_classifier(LabelledFrames(frames, labels, splits(60), CLASSES, MAPPING),
                           tmp_path / "sizes", epochs=1,
                           noise_robustness=[0.0, 0.3], **FAST)
    m = read_manifest(out)
    assert m.metrics["test"]["n"] == 12 and len(m.metrics["noise_robustness"]["rows"]) == 2
    assert load_artifact(out).predict(frames[:3]).shape == (3, 4)


def test_soft_labels_train_against_vote_distributions(tmp_path: Path) -> None:
    images, labels = shapes(360, seed=3)
    rng = np.random.default_rng(3)
    # five simulated annotators: right with p = 0.7, otherwise a random label
    votes = np.where(rng.random((len(labels), 5)) < 0.7, labels[:, None], rng.integers(0, 4, (len(labels), 5)))
    soft = np.stack([np.bincount(v, minlength=4) for v in votes]).astype(np.float64)
    split = splits(len(images))
    out = train_classifier(LabelledFrames(images, soft, split, CLASSES, MAPPING),
                           tmp_path / "soft", epochs=10, patience=4,
                           **FAST)
    m = read_manifest(out)
    assert m.params["data"]["soft_labels"] is True
    assert m.metrics["labels_compared"].startswith("argmax")
    # the class mass, not a count of argmax labels, drives the weights
    assert m.params["data"]["train_class_mass"]["S"] == pytest.approx(
        (soft[split == "train"] / 5)[:, 3].sum(), abs=1e-3)
    assert m.metrics["test"]["accuracy"] >= m.metrics["baseline"]["accuracy"] + 0.25


def test_soft_cross_entropy_matches_its_formula() -> None:
    logits = torch.tensor([[2.0, 0.0, -1.0], [0.5, 0.5, 0.0]])
    target = torch.tensor([[0.5, 0.5, 0.0], [0.0, 0.0, 1.0]])
    weight = torch.tensor([1.0, 2.0, 3.0])
    logp = torch.log_softmax(logits, 1)
    manual = -(0.5 * logp[0, 0] + 0.5 * 2.0 * logp[0, 1] + 3.0 * logp[1, 2]) / 2
    assert float(soft_cross_entropy(logits, target, weight)) == pytest.approx(float(manual))
    hard = torch.nn.functional.cross_entropy(logits, torch.tensor([0, 2]))
    assert float(soft_cross_entropy(logits, torch.eye(3)[[0, 2]], None)) == pytest.approx(float(hard))


def test_balance_weights_follow_the_paper_formula() -> None:
    labels = np.array([0] * 6 + [1] * 3 + [2] * 1)
    onehot = np.eye(4)[labels]  # class 3 never occurs
    w = class_balance_weights(onehot)
    # n_samples / (n_classes x class_count) over the three classes that occur
    assert w.tolist() == pytest.approx([10 / (3 * 6), 10 / (3 * 3), 10 / (3 * 1), 0.0])
    s = sample_weights(onehot)
    assert s.sum() == pytest.approx(len(labels))
    # a draw with these weights sees each occurring class about equally often
    draws = torch.multinomial(torch.tensor(s), 30000, replacement=True, generator=torch.Generator().manual_seed(0))
    freq = np.bincount(labels[draws.numpy()], minlength=3) / 30000
    assert freq == pytest.approx([1 / 3] * 3, abs=0.02)


def test_sampling_and_class_weights_each_balance_the_learned_prior(tmp_path: Path) -> None:
    # every frame the same: the network can learn nothing but the label prior it is trained towards
    frame = np.random.default_rng(0).integers(0, 256, (16, 16, 3)).astype(np.uint8)
    x = np.repeat(frame[None], 100, axis=0)
    y = (np.arange(100) % 10 == 0).astype(np.int64)  # 10 % rare class
    two, mapping = ["a", "b"], {"a": "1:euler:ode", "b": "10:euler:ode"}
    rare = {}
    for name, bs, cw in [("none", False, False), ("sampling", True, False), ("weights", False, True),
                         ("both", True, True)]:
        out = train_classifier(LabelledFrames(x, y, np.array(["train"] * 100), two, mapping),
                               tmp_path / name, epochs=15,
                               batch_size=50, balanced_sampling=bs, class_weighting=cw, **FAST)
        m = read_manifest(out)
        assert m.params["train"]["balanced_sampling"] is bs and m.params["train"]["class_weighting"] is cw
        assert m.metrics["training"]["class_weights"] == {"a": pytest.approx(100 / (2 * 90)), "b": 5.0}
        rare[name] = float(load_artifact(out).predict(frame[None])[0, 1])
    assert rare["none"] < 0.2  # the data's 10 %
    assert 0.35 < rare["sampling"] < 0.7 and 0.35 < rare["weights"] < 0.7  # each alone: balanced, 50 %
    assert rare["both"] > 0.75  # together (the paper's recipe) they over-correct towards the rare class


def test_cancel_leaves_nothing_at_out(tmp_path: Path) -> None:
    images, labels = shapes(160, seed=5)
    calls = {"n": 0}

    def stop_on_third_call() -> bool:
        calls["n"] += 1
        return calls["n"] >= 3

    out = tmp_path / "cancelled"
    with pytest.raises(Cancelled):
        train_classifier(LabelledFrames(images, labels, splits(160), CLASSES, MAPPING),
                         out, epochs=20, batch_size=16,
                         should_stop=stop_on_third_call, **FAST)
    assert calls["n"] == 3
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_cancel_after_training_still_leaves_nothing(tmp_path: Path) -> None:
    images, labels = shapes(120, seed=6)
    seen: list[str] = []
    out = tmp_path / "late"
    with pytest.raises(Cancelled):
        train_classifier(LabelledFrames(images, labels, splits(120), CLASSES, MAPPING), out, epochs=2,
                         progress=lambda f, msg: seen.append(msg),
                         should_stop=lambda: any(s.startswith("epoch 2/2") for s in seen), **FAST)
    assert seen and seen[-1].startswith("epoch 2/2")
    assert list(tmp_path.iterdir()) == []


def test_resume_from_checkpoint_matches_an_uninterrupted_run(tmp_path: Path) -> None:
    images, labels = shapes(200, seed=7)
    split = splits(200)
    params = {"epochs": 4, "patience": 10, "batch_size": 32, "augment": True, "latency_runs": 3, "image_size": 16}
    full = train_classifier(LabelledFrames(images, labels, split, CLASSES, MAPPING),
                            tmp_path / "full", seed=11, **params)

    ck = tmp_path / "ck"
    fractions: list[float] = []
    messages: list[str] = []

    def progress(fraction: float, message: str) -> None:
        fractions.append(fraction)
        messages.append(message)

    with pytest.raises(Cancelled):
        train_classifier(LabelledFrames(images, labels, split, CLASSES, MAPPING),
                         tmp_path / "resumed", seed=11, progress=progress,
                         checkpoint_dir=ck, should_stop=lambda: any(m.startswith("epoch 2/") for m in messages),
                         **params)
    assert (ck / CHECKPOINT).is_file() and not (tmp_path / "resumed").exists()
    assert fractions == sorted(fractions) and 0 < fractions[-1] < 1

    # a different run must not pick up this state
    with pytest.raises(TrainingError, match="different training run"):
        train_classifier(LabelledFrames(images, labels, split, CLASSES, MAPPING),
                         tmp_path / "other", seed=12, checkpoint_dir=ck,
                         **params)

    resumed = train_classifier(LabelledFrames(images, labels, split, CLASSES, MAPPING),
                               tmp_path / "resumed", seed=11,
                               checkpoint_dir=ck, **params)
    a, b = read_manifest(full), read_manifest(resumed)
    assert b.metrics["training"]["resumed_from_epoch"] == 2 and a.metrics["training"]["resumed_from_epoch"] == 0
    assert b.metrics["training"]["epochs_run"] == 4
    wa, wb = load_file(str(full / "model.safetensors")), load_file(str(resumed / "model.safetensors"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a.metrics["test"] == b.metrics["test"]
    assert not (ck / CHECKPOINT).exists()  # a finished run drops its resume state


def test_same_seed_same_model_different_seed_different_model(tmp_path: Path) -> None:
    images, labels = shapes(96, seed=8)
    split = splits(96)
    runs = [train_classifier(LabelledFrames(images, labels, split, CLASSES, MAPPING),
                             tmp_path / f"r{i}", seed=s, epochs=2,
                             **{**FAST, "augment": True}) for i, s in enumerate([1, 1, 2])]
    w = [load_file(str(r / "model.safetensors")) for r in runs]
    assert all(torch.equal(w[0][k], w[1][k]) for k in w[0])
    assert not all(torch.equal(w[0][k], w[2][k]) for k in w[0])


@pytest.mark.parametrize("monitor", ["val_accuracy", "val_balanced_accuracy"])
def test_early_stopping_keeps_the_best_epoch_of_the_monitored_score(tmp_path: Path, monitor: str) -> None:
    images, labels = shapes(120, seed=12)
    out = train_classifier(LabelledFrames(images, labels, splits(120, val=0.3), CLASSES, MAPPING),
                           tmp_path / monitor, epochs=4,
                           patience=1, monitor=monitor, batch_size=16, **FAST)
    m = read_manifest(out)
    hist = json.loads((out / "history.json").read_text())["history"]
    scores = [h[monitor] for h in hist]
    best = int(np.argmax(scores)) + 1  # the first best epoch
    assert m.metrics["training"]["best_epoch"] == best
    # patience 1: training ends at the first epoch that does not improve on the best so far
    assert m.metrics["training"]["epochs_run"] == min(4, next(
        (i + 1 for i in range(1, len(scores)) if scores[i] <= max(scores[:i])), 4))
    # the kept weights are that epoch's: the validation score recomputed from the artifact matches
    val = np.flatnonzero(splits(120, val=0.3) == "val")
    pred = load_artifact(out).predict(images[val]).argmax(1)
    if monitor == "val_accuracy":
        assert float((pred == labels[val]).mean()) == pytest.approx(scores[best - 1], abs=1e-6)


def test_training_leaves_the_callers_rng_alone(tmp_path: Path) -> None:
    images, labels = shapes(64, seed=9)
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    train_classifier(LabelledFrames(images, labels, splits(64), CLASSES, MAPPING),
                     tmp_path / "x", epochs=1, **FAST)
    assert torch.equal(torch.rand(3), expected)


def test_resnet18_variant_trains_and_loads(tmp_path: Path) -> None:
    from torchvision.models import resnet18

    images, labels = shapes(80, seed=10)
    weights = tmp_path / "resnet18.pth"
    torch.manual_seed(0)
    torch.save(resnet18(weights=None).state_dict(), weights)
    out = train_classifier(LabelledFrames(images, labels, splits(80), CLASSES, MAPPING),
                           tmp_path / "r18", kind="resnet18",
                           epochs=1, image_size=32, augment=False, latency_runs=3, pretrained_weights=str(weights))
    m = read_manifest(out)
    assert m.kind == "resnet18" and m.params["model"]["image_size"] == 32
    assert m.params["pretrained"]["file"] == "resnet18.pth" and len(m.params["pretrained"]["sha256"]) == 64
    clf = load_artifact(out)
    probs = clf.predict(images[:5])
    assert probs.shape == (5, 4) and np.allclose(probs.sum(1), 1, atol=1e-5)


def _args(**change: object) -> dict[str, object]:
    """train_classifier's arguments for 20 small frames, with the given data fields (images, targets, split,
    classes, mapping) or call arguments changed."""
    images, labels = shapes(20, seed=0)
    fields: dict[str, object] = {"images": images, "targets": labels, "split": splits(20), "classes": CLASSES,
                                 "mapping": MAPPING}
    call = {k: v for k, v in change.items() if k not in fields}
    fields.update({k: v for k, v in change.items() if k in fields})
    return {"data": LabelledFrames(**fields), **call}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"images": np.zeros((20, 8, 8, 3), np.float32)}, "images: expected uint8"),
        ({"images": [np.zeros((8, 8), np.uint8)] * 20}, r"images\[0\]"),
        ({"targets": np.full(20, 7)}, r"targets: class indices must lie in \[0, 3\]"),
        ({"targets": np.zeros((20, 3))}, r"targets: soft labels must have shape \(20, 4\)"),
        ({"targets": -np.ones((20, 4))}, "targets: soft labels must be finite and >= 0"),
        ({"targets": np.zeros(19, int)}, "targets: 19 labels for 20 images"),
        ({"split": np.array(["train"] * 19 + ["holdout"])}, r"split: unknown value\(s\) \['holdout'\]"),
        ({"split": np.array(["test"] * 19 + ["train"])}, "split: at least two training images"),
        ({"classes": ["I", "I", "G", "S"]}, "classes: labels repeat"),
        ({"mapping": {"I": "1:euler:ode"}}, r"mapping: no triple for classes \['N', 'G', 'S'\]"),
        ({"kind": "vit"}, "kind: unknown classifier kind 'vit'"),
        ({"epochz": 3}, r"params: unknown parameter\(s\) \['epochz'\]"),
        ({"epochs": 0}, "params.epochs: input should be greater than or equal to 1, got 0"),
        ({"epochs": True}, "params.epochs: input should be a valid integer"),
        ({"monitor": "loss"}, "params.monitor: input should be 'val_loss', 'val_accuracy'"),
        ({"color_jitter": [0.1]}, "params.color_jitter"),
        ({"noise_augment": -0.1}, "params.noise_augment: input should be greater than or equal to 0"),
        ({"noise_augment": True}, "params.noise_augment"),
        ({"pretrained_weights": "/nowhere.pth"}, "params.pretrained_weights: only the resnet18"),
        ({"kind": "resnet18", "pretrained_weights": "/nowhere.pth"}, "/nowhere.pth: no such file"),
        ({"image_size": 20}, "params.image_size: the cnn needs a multiple of 8"),
    ],
)
def test_bad_input_gives_one_clear_error(tmp_path: Path, change: dict[str, object], message: str) -> None:
    with pytest.raises(TrainingError, match=message):
        train_classifier(out=tmp_path / "never", **_args(**change))
    assert not (tmp_path / "never").exists()


def test_existing_out_is_refused_before_training(tmp_path: Path) -> None:
    (tmp_path / "taken").mkdir()
    with pytest.raises(ArtifactError, match="already exists"):
        train_classifier(out=tmp_path / "taken", should_stop=lambda: pytest.fail("training started"), **_args())


def test_presets_set_their_fields_and_given_fields_win() -> None:
    paper = TrainParams.from_mapping({"preset": "paper"})
    assert paper.balanced_sampling and paper.class_weighting and paper.preset == "paper"
    # the default corrects the imbalance once (sampling only)
    default = TrainParams.from_mapping({})
    assert default.balanced_sampling and not default.class_weighting and default.preset is None
    mixed = TrainParams.from_mapping({"preset": "paper", "class_weighting": False}, epochs=3)
    assert not mixed.class_weighting and mixed.epochs == 3
    with pytest.raises(TrainingError, match="params.preset: unknown preset 'fast'"):
        TrainParams.from_mapping({"preset": "fast"})
    with pytest.raises(TrainingError, match="params: expected an object"):
        TrainParams.from_mapping(["paper"])  # type: ignore[arg-type]


def test_prior_adjustment_undoes_each_balancing() -> None:
    onehot = np.eye(2)[[0] * 9 + [1]]  # 90 % / 10 %
    assert prior_adjustment(onehot, False, False) == pytest.approx([0.0, 0.0])
    # sampling trains under 50 / 50: back to 90 / 10
    assert prior_adjustment(onehot, True, False) == pytest.approx([np.log(0.9 / 0.5), np.log(0.1 / 0.5)])
    assert prior_adjustment(onehot, False, True) == pytest.approx([np.log(0.9 / 0.5), np.log(0.1 / 0.5)])
    # both: the rare class carries 90 % of the loss
    assert prior_adjustment(onehot, True, True) == pytest.approx([np.log(0.9 / 0.1), np.log(0.1 / 0.9)])
    # a class without training mass gets no adjustment
    assert prior_adjustment(np.eye(3)[[0, 0, 1]], True, False)[2] == 0.0


def test_prior_correction_gives_back_the_data_prior(tmp_path: Path) -> None:
    # the setting of the balancing test above: only the prior can be learned
    frame = np.random.default_rng(0).integers(0, 256, (16, 16, 3)).astype(np.uint8)
    x = np.repeat(frame[None], 100, axis=0)
    y = (np.arange(100) % 10 == 0).astype(np.int64)
    two, mapping = ["a", "b"], {"a": "1:euler:ode", "b": "10:euler:ode"}
    for name, cw in [("sampling", False), ("both", True)]:
        out = train_classifier(LabelledFrames(x, y, np.array(["train"] * 100), two, mapping),
                               tmp_path / name, epochs=15,
                               batch_size=50, class_weighting=cw, prior_correction=True, **FAST)
        m = read_manifest(out)
        adj = m.metrics["training"]["prior_adjustment"]
        assert adj["b"] < 0 < adj["a"]
        # balanced training alone learns 50 % (sampling) or 90 % (both); corrected it answers the data's 10 %
        assert float(load_artifact(out).predict(frame[None])[0, 1]) < 0.2, name


def test_batched_augmentation_flips_rotates_and_jitters_per_image() -> None:
    batch = torch.from_numpy(shapes(64, seed=2, size=16)[0]).permute(0, 3, 1, 2).contiguous()
    off = {"flip": False, "rotation": 0.0, "color_jitter": [0.0, 0.0, 0.0, 0.0]}
    assert augmenter(TrainParams.from_mapping(off)) is None
    torch.manual_seed(0)
    flipped = augmenter(TrainParams.from_mapping({**off, "flip": True}))(batch)
    same = (flipped == batch).flatten(1).all(1)
    mirrored = (flipped == batch.flip(-1)).flatten(1).all(1)
    assert flipped.dtype == torch.uint8 and bool((same | mirrored).all())
    assert 10 < int(mirrored.sum()) < 54  # drawn per image, p = 0.5
    torch.manual_seed(0)
    bright = augmenter(TrainParams.from_mapping({**off, "color_jitter": [0.5, 0, 0, 0]}))(batch)
    ratio = bright.float().sum((1, 2, 3)) / batch.float().sum((1, 2, 3))
    assert float(ratio.std()) > 0.1  # each image its own factor
    torch.manual_seed(0)
    turned = augmenter(TrainParams.from_mapping({**off, "rotation": 30.0}))(batch)
    assert not torch.equal(turned, batch)
    # a rotation about the centre keeps the centre pixel (up to interpolation)
    centre = (turned[:, :, 7:9, 7:9].float() - batch[:, :, 7:9, 7:9].float()).abs().mean()
    assert float(centre) < float((turned.float() - batch.float()).abs().mean())
    torch.manual_seed(0)
    again = augmenter(TrainParams.from_mapping({**off, "rotation": 30.0}))(batch)
    assert torch.equal(turned, again)  # seeded: training stays deterministic


def test_one_cancelled_class_for_every_classifier_kind() -> None:
    from classifiers.errors import Cancelled as Shared
    from classifiers.vlm.errors import Cancelled as FromVLM

    # app/jobs catches a cancel by one name whatever the kind raised it
    assert Cancelled is Shared is FromVLM


def test_noise_augmentation_noises_half_the_stored_frames_before_equalisation() -> None:
    """Noise goes on the stored frame, then the usual resize and equalisation: a noised row is what
    prepare() makes of a noisy frame, a clean row is exactly the clean prepared frame; about half are noised."""
    from classifiers.preprocess import prepare

    flat = np.full((200, 24, 24, 3), 128, np.uint8)  # a flat frame: any noise shows after equalisation
    flat[:, 8:12, 8:12] = 200
    params = TrainParams.from_mapping({"noise_augment": 0.1, "image_size": 8})
    rows = np.arange(200)
    torch.manual_seed(0)
    batch = noisy_batches(flat, 8, params)(rows)
    clean = prepare(flat, 8, True)
    assert batch.shape == clean.shape == (200, 3, 8, 8) and batch.dtype == torch.uint8
    same = (batch == clean).flatten(1).all(dim=1)
    assert 70 <= int(same.sum()) <= 130  # half noised (p = 0.5), a few with a sigma too small to show
    torch.manual_seed(0)
    assert torch.equal(noisy_batches(flat, 8, params)(rows), batch)  # torch's seeded RNG: reproducible
    # a list of frames of different sizes takes the same path, frame by frame
    mixed = [flat[0], np.full((32, 32, 3), 90, np.uint8)]
    assert noisy_batches(mixed, 8, params)(np.array([0, 1])).shape == (2, 3, 8, 8)


def test_noise_augmented_training_runs_and_is_recorded(tmp_path: Path) -> None:
    images, labels = shapes(96, seed=3)
    split = splits(96)
    out = train_classifier(LabelledFrames(images, labels, split, CLASSES, MAPPING),
                           tmp_path / "noisy", seed=0, epochs=2,
                           noise_augment=0.1, noise_robustness=[0.0, 0.1], **FAST)
    plain = train_classifier(LabelledFrames(images, labels, split, CLASSES, MAPPING),
                             tmp_path / "plain", seed=0, epochs=2, **FAST)
    m = read_manifest(out)
    assert m.params["train"]["noise_augment"] == 0.1 and read_manifest(plain).params["train"]["noise_augment"] == 0
    assert [r["sigma"] for r in m.metrics["noise_robustness"]["rows"]] == [0.0, 0.1]
    wa, wb = load_file(str(out / "model.safetensors")), load_file(str(plain / "model.safetensors"))
    assert not all(torch.equal(wa[k], wb[k]) for k in wa)  # the noisy batches changed what was learned
