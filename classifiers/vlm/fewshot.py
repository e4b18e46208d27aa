"""The few-shot VLM classifier: the paper's multi-image prompt scored on a local model (or a chat endpoint).

Artifact kind ``fewshot-vlm`` (registered on import)::

    ARTIFACT/
      manifest.json      params.model = {path, config_hash, model_type}; params.exemplars; metrics.held_out
      prompt.json        classes, meanings, instruction, the rendered prompt text (<image> marks the images)
      exemplars.json     [{label, file, index, agreement, episode}] in prompt order
      exemplars/NN_K.png the exemplar frames (lossless), NN = class position, K = shot
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from classifiers.artifact import Manifest, register_kind, write_artifact
from classifiers.data import LabelledFrames
from classifiers.vlm.endpoint import EndpointClient
from classifiers.vlm.errors import Cancelled, VLMError
from classifiers.vlm.evaluation import evaluate_frames, held_out_mask, majority_baseline, write_confusion
from classifiers.vlm.loading import DEFAULT_IMAGE_SIZE, LoadedVLM, ModelRef, load_vlm, pixel_budget
from classifiers.vlm.prompt import (
    PAPER_INSTRUCTION,
    Exemplar,
    Prompt,
    PromptSpec,
    as_uint8_rgb,
    fewshot_prompt,
    hard_labels,
    resize,
    select_exemplars,
)
from classifiers.vlm.scoring import LabelScorer, encode

KIND = "fewshot-vlm"
Progress = Callable[[float, str], None]


class FewShotClassifier:
    """``classes`` and ``predict(images) -> (B, C)`` probabilities: one prompt per frame, exemplars first."""

    def __init__(
        self,
        spec: PromptSpec,
        exemplars: Mapping[str, Sequence[np.ndarray]],
        *,
        vlm: LoadedVLM | None = None,
        endpoint: EndpointClient | None = None,
        image_size: int = DEFAULT_IMAGE_SIZE,
        batch_size: int = 1,
    ) -> None:
        if (vlm is None) == (endpoint is None):
            raise VLMError("few-shot classifier: give exactly one of a local model or an endpoint")
        self.spec = spec
        self.classes = list(spec.classes)
        self.image_size = image_size
        self.exemplars = {
            label: [resize(as_uint8_rgb(im, f"exemplar {label}"), image_size) for im in exemplars.get(label, ())]
            for label in self.classes
        }
        self.vlm = vlm
        self.endpoint = endpoint
        self.scorer = LabelScorer(vlm, self.classes, batch_size=batch_size) if vlm is not None else None

    def prompt(self, image: np.ndarray) -> Prompt:
        return fewshot_prompt(self.spec, self.exemplars, resize(as_uint8_rgb(image, "query image"), self.image_size))

    def prompt_tokens(self) -> int | None:
        """Tokens of one prompt on the local model (exemplars + query), None for an endpoint."""
        if self.vlm is None:
            return None
        blank = np.zeros((self.image_size, self.image_size, 3), np.uint8)
        enc = encode(self.vlm.processor, [self.prompt(blank)], "cpu")
        return int(enc["attention_mask"].sum())

    def predict(self, images: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        prompts = [self.prompt(im) for im in images]
        if self.scorer is not None:
            return self.scorer.probs(prompts)
        assert self.endpoint is not None
        rows = [self.endpoint.classify(p, self.classes)[1] for p in prompts]
        return np.stack(rows) if rows else np.zeros((0, len(self.classes)), np.float32)


def _check_inputs(images: Any, targets: Any, classes: Sequence[str]) -> tuple[list[np.ndarray], np.ndarray]:
    if len(images) != len(targets):
        raise VLMError(f"images: {len(images)} images but {len(targets)} targets")
    imgs = [as_uint8_rgb(im, f"images[{i}]") for i, im in enumerate(images)]
    hard_labels(np.asarray(targets), len(classes))
    return imgs, np.asarray(targets)


def choose_exemplars(
    images: Sequence[np.ndarray],
    targets: np.ndarray,
    classes: Sequence[str],
    shots: int,
    *,
    split: Sequence[str] | None = None,
    agreement: Sequence[float] | None = None,
    episodes: Sequence[Any] | None = None,
) -> tuple[dict[str, list[np.ndarray]], dict[str, list[Exemplar]]]:
    """Exemplar images per label from the training split (all frames when no split is given)."""
    eligible = None if split is None else np.asarray(split).astype(str) == "train"
    picked = select_exemplars(targets, classes, shots, agreement=agreement, episodes=episodes, eligible=eligible)
    return {lab: [images[e.index] for e in ex] for lab, ex in picked.items()}, picked


def build_fewshot(
    data: LabelledFrames,
    out: str | os.PathLike[str],
    *,
    shots: int = 3,
    model_path: str | os.PathLike[str] | None = None,
    vlm: LoadedVLM | None = None,
    meanings: Mapping[str, str] | None = None,
    instruction: str = PAPER_INSTRUCTION,
    image_size: int = DEFAULT_IMAGE_SIZE,
    snapshot: Mapping[str, Any] | None = None,
    device: str | None = None,
    precision: str = "auto",
    evaluate_held_out: bool = True,
    study_shots: Sequence[int] = (),
    progress: Progress | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> Path:
    """Choose exemplars, evaluate on the held-out split and write a ``fewshot-vlm`` artifact at ``out``.

    ``data.targets``: class indices (N,) or vote distributions (N, C); ``data.split``: "train"/"val"/"test" per
    frame (exemplars come from "train", evaluation from "test", else "val"); ``data.agreement`` and
    ``data.episodes`` rank the exemplar candidates. ``study_shots``, e.g. (1, 2, 3), adds the paper's
    images-per-category study to the metrics. Cancelled (from ``should_stop``) leaves nothing at ``out``.
    """
    classes = list(data.classes)
    imgs, targets = _check_inputs(data.images, data.targets, classes)
    spec = PromptSpec(classes, dict(meanings or {}), instruction)
    say = progress or (lambda f, m: None)
    if vlm is None:
        say(0.0, "loading the VLM")
        vlm = load_vlm(model_path, device=device, precision=precision, image_size=image_size)

    def classifier(k: int) -> tuple[FewShotClassifier, dict[str, list[Exemplar]]]:
        ex_images, picked = choose_exemplars(imgs, targets, classes, k, split=data.split,
                                             agreement=data.agreement, episodes=data.episodes)
        return FewShotClassifier(spec, ex_images, vlm=vlm, image_size=image_size), picked

    clf, picked = classifier(shots)
    held = _held_out(imgs, targets, data.split, classes)
    studies = sorted(set(int(k) for k in study_shots)) if held.images else []
    first = 1 if evaluate_held_out and held.images else 0
    stage = _stages(say, first + len(studies))
    metrics: dict[str, Any] = {"held_out_split": held.name}
    if first:
        metrics.update(_held_out_scores(clf, held, classes, stage(0), should_stop))
    if studies:
        metrics["shots_study"] = [_shots_row(k, classifier(k)[0], held, classes, stage(first + i), should_stop)
                                  for i, k in enumerate(studies)]
    if should_stop is not None and should_stop():
        raise Cancelled("few-shot build cancelled")
    write_fewshot_artifact(out, clf, picked, vlm.ref, data.mapping, metrics=metrics, snapshot=snapshot,
                           shots=shots)
    say(1.0, f"wrote {out}")
    return Path(out)


@dataclass
class _HeldOut:
    """The frames a few-shot classifier is scored on ("test", else "val") and the training split's labels."""

    name: str
    images: list[np.ndarray]
    labels: np.ndarray
    train_labels: np.ndarray


def _held_out(imgs: list[np.ndarray], targets: np.ndarray, split: Sequence[str] | None,
              classes: Sequence[str]) -> _HeldOut:
    mask, name = held_out_mask(split, len(imgs))
    hard, _ = hard_labels(targets, len(classes))
    train_mask = np.ones(len(imgs), bool) if split is None else np.asarray(split).astype(str) == "train"
    return _HeldOut(name, [imgs[i] for i in np.flatnonzero(mask)], hard[mask], hard[train_mask])


def _stages(say: Progress, n: int) -> Callable[[int], Progress]:
    """``stage(i)``: the reporter of the i-th of n evaluations, which share 5 % .. 95 % of the progress."""
    def stage(i: int) -> Progress:
        def report(f: float, m: str) -> None:
            say(0.05 + 0.9 * (i + f) / max(n, 1), m)
        return report
    return stage


def _held_out_scores(clf: FewShotClassifier, held: _HeldOut, classes: Sequence[str], report: Progress,
                     should_stop: Callable[[], bool] | None) -> dict[str, Any]:
    scores, _, latency = evaluate_frames(clf, held.images, held.labels, classes, progress=report,
                                         should_stop=should_stop)
    return {held.name: scores, "latency": latency,
            "baseline": majority_baseline(held.train_labels, held.labels, classes)}


def _shots_row(k: int, clf: FewShotClassifier, held: _HeldOut, classes: Sequence[str], report: Progress,
               should_stop: Callable[[], bool] | None) -> dict[str, Any]:
    """One row of the images-per-category study: the held-out scores with k exemplars per label."""
    scores, _, latency = evaluate_frames(clf, held.images, held.labels, classes, progress=report,
                                         should_stop=should_stop)
    return {"shots": k, "n": scores["n"], "accuracy": scores["accuracy"], "macro_f1": scores["macro_f1"],
            "latency": latency}


def write_fewshot_artifact(
    out: str | os.PathLike[str],
    clf: FewShotClassifier,
    picked: Mapping[str, Sequence[Exemplar]],
    ref: ModelRef,
    mapping: Mapping[str, str],
    *,
    metrics: Mapping[str, Any] | None = None,
    snapshot: Mapping[str, Any] | None = None,
    shots: int | None = None,
    overwrite: bool = False,
) -> Path:
    from PIL import Image

    missing = [c for c in clf.classes if c not in mapping]
    if missing:
        raise VLMError(f"mapping: no triple for labels {missing}")
    lo, hi = pixel_budget(clf.vlm.processor.image_processor) if clf.vlm is not None else (None, None)
    records: list[dict[str, Any]] = []
    for ci, label in enumerate(clf.classes):
        for k, e in enumerate(picked.get(label, ())):
            records.append({"label": label, "file": f"exemplars/{ci:02d}_{k}.png", "index": e.index,
                            "agreement": e.agreement, "episode": e.episode})
    manifest = Manifest(
        kind=KIND,
        classes=list(clf.classes),
        mapping={c: mapping[c] for c in clf.classes},
        preprocessing={"image_size": clf.image_size, "resize": "bilinear square",
                       "min_pixels": lo, "max_pixels": hi},
        metrics=dict(metrics or {}),
        snapshot=dict(snapshot or {}),
        params={"model": ref.to_dict(), "shots": shots,
                "exemplars": [{k: r[k] for k in ("label", "index", "episode", "agreement")} for r in records],
                "prompt_tokens": clf.prompt_tokens()},
    )
    with write_artifact(out, manifest, overwrite=overwrite) as tmp:
        (tmp / "exemplars").mkdir()
        for r in records:
            k = int(r["file"].rsplit("_", 1)[1].split(".")[0])
            Image.fromarray(clf.exemplars[r["label"]][k]).save(tmp / r["file"])
        blank = np.zeros((clf.image_size, clf.image_size, 3), np.uint8)
        prompt = {**clf.spec.to_dict(), "rendered": clf.prompt(blank).text()}
        (tmp / "prompt.json").write_text(json.dumps(prompt, indent=2) + "\n")
        (tmp / "exemplars.json").write_text(json.dumps(records, indent=2) + "\n")
        split_name = manifest.metrics.get("held_out_split")
        if split_name in manifest.metrics:
            scores = manifest.metrics[split_name]
            write_confusion(tmp, scores, clf.classes,
                            f"few-shot VLM, {split_name} split: accuracy {scores['accuracy']:.3f}")
    return Path(out)


def resolve_artifact_model(folder: Path, manifest: Manifest, model_path: str | os.PathLike[str] | None) -> str:
    """The base model folder for an artifact: the option, else the recorded path if it exists, else DASIP_VLM_PATH."""
    if model_path is not None:
        return str(model_path)
    recorded = str(manifest.params.get("model", {}).get("path", ""))
    if recorded and Path(recorded).is_dir():
        return recorded
    env = os.environ.get("DASIP_VLM_PATH")
    if env:
        return env
    if recorded:
        return recorded  # maybe a hub id; resolve_source says what is wrong with it
    raise VLMError(f"{folder}: the manifest names no base model; pass model_path or set DASIP_VLM_PATH")


def check_model_hash(folder: Path, manifest: Manifest, ref: ModelRef) -> None:
    want = manifest.params.get("model", {}).get("config_hash")
    if want and want != ref.config_hash:
        raise VLMError(
            f"{folder}: the model at {ref.path} is not the one this artifact was made with "
            f"(config hash {ref.config_hash[:12]} != {str(want)[:12]}); pass check_hash=False to use it anyway"
        )


def load_fewshot(
    folder: Path,
    manifest: Manifest,
    *,
    model_path: str | os.PathLike[str] | None = None,
    vlm: LoadedVLM | None = None,
    endpoint: str | None = None,
    endpoint_model: str = "default",
    device: str | None = None,
    precision: str = "auto",
    batch_size: int = 1,
    check_hash: bool = True,
) -> FewShotClassifier:
    """Loader of kind ``fewshot-vlm``: options pick the model folder, or a chat endpoint URL instead."""
    from PIL import Image

    folder = Path(folder)
    try:
        spec = PromptSpec.from_dict(json.loads((folder / "prompt.json").read_text()))
        records = json.loads((folder / "exemplars.json").read_text())
    except (OSError, ValueError) as exc:
        raise VLMError(f"{folder}: prompt.json or exemplars.json unreadable ({exc})") from None
    if spec.classes != manifest.classes:
        raise VLMError(f"{folder}: prompt.json classes {spec.classes} differ from the manifest's {manifest.classes}")
    exemplars: dict[str, list[np.ndarray]] = {c: [] for c in spec.classes}
    for r in records:
        if r.get("label") not in exemplars:
            raise VLMError(f"{folder}: exemplars.json names an unknown label {r.get('label')!r}")
        exemplars[r["label"]].append(np.asarray(Image.open(folder / r["file"]).convert("RGB")))
    image_size = int(manifest.preprocessing.get("image_size", DEFAULT_IMAGE_SIZE))
    if endpoint is not None:
        return FewShotClassifier(spec, exemplars, endpoint=EndpointClient(endpoint, model=endpoint_model),
                                 image_size=image_size)
    if vlm is None:
        vlm = load_vlm(resolve_artifact_model(folder, manifest, model_path), device=device, precision=precision,
                       image_size=image_size)
    if check_hash:
        check_model_hash(folder, manifest, vlm.ref)
    return FewShotClassifier(spec, exemplars, vlm=vlm, image_size=image_size, batch_size=batch_size)


register_kind(KIND, load_fewshot)
