"""Classifier training jobs: train-cnn, train-resnet18 (classifiers.training), fewshot-vlm and lora-vlm
(classifiers.vlm). Each trains on a label snapshot and hands one artifact to the registry.

Each kind's params are a pydantic model (the form's schema, the 422s): the label snapshot and the mapping
(SnapshotTraining) plus the trainer's own parameter model, classifiers.params.TrainParams (train-cnn,
train-resnet18) or classifiers.vlm.params.LoraParams (lora-vlm), which the job model extends: every trainer
parameter is a field of the job, declared and checked once, in classifiers, and the runner hands the trainer
those fields. Submitting checks everything that can be checked without training: the project or snapshot (a
job started from a project freezes its current consensus labels into a snapshot right then, so every attempt
of the job sees the same labels), the mapping (a preset or label -> triple covering every class), the
parameters and, for the VLM kinds, the model folder when one is named. Earlier versions took the trainer's
less common parameters as one object (``train``, ``lora``): such a request or stored job still validates, its
keys lifted to the top level.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, Field, model_validator

from app.jobs.context import JobContext
from app.jobs.registry import JobKind, Prepared, SubmitContext, main_fields, not_from_web
from app.jobs.service import gpu_worker_alive
from app.models import Project
from app.services import snapshots as snapshot_service
from app.services.artifacts import summarize_metrics
from app.services.errors import Invalid, NotFound
from app.services.projects import DEFAULT_LABELS, get_project
from classifiers.artifact import read_manifest
from classifiers.config import study
from classifiers.params import TrainParams
from classifiers.vlm.params import DEFAULT_IMAGE_SIZE, LoraParams, Precision
from policy.configs import Config, FieldError
from policy.triple import MAPPING_PRESETS, MappingChoice, format_mapping, parse_mapping

# The trainers (classifiers.training, classifiers.vlm: torch, transformers) are imported inside the runners;
# their parameter models (classifiers.params, classifiers.vlm.params) import no torch.

MAPPING_HELP = "label -> triple: a preset (paper, paper-3level) or an object like {\"I\": \"1:euler:ode:none\"}"
MODELS_DIR = "models"  # under the data dir: model folders (VLMs) and weight files (ResNet-18) jobs may name


class JobInputError(ValueError):
    """A job's input that turned out unusable on the worker (a frame file gone, no model folder there)."""


class SnapshotTraining(Config):
    """What every classifier training takes: the labels (a project's, frozen now, or a snapshot), the mapping."""

    project: str | None = Field(None, min_length=1, max_length=200,
                                description="project name: its current consensus labels are frozen into a snapshot")
    snapshot: str | None = Field(None, min_length=1, max_length=200,
                                 description="train on this snapshot (snap-...) instead of a new one")
    mapping: MappingChoice = Field("paper", description=MAPPING_HELP)
    labels: Literal["soft", "hard"] = Field("soft", description="soft: the vote distribution of each frame; hard: "
                                                                "its consensus label")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    # set on submission
    snapshot_hash: str | None = not_from_web()
    mapping_preset: str | None = not_from_web()
    # a kind whose params extend a trainer's model: (the one object earlier versions took its less common
    # parameters in, that model, where an earlier submission recorded what the trainer got)
    trainer_object: ClassVar[tuple[str, type[BaseModel], str | None] | None] = None

    @classmethod
    def field_names(cls) -> set[str]:
        names = super().field_names()
        return names | {cls.trainer_object[0]} if cls.trainer_object else names

    @model_validator(mode="before")
    @classmethod
    def _lift_trainer_object(cls, data: Any) -> Any:
        return _lifted(data, *cls.trainer_object) if cls.trainer_object else data


# ------------------------------------------------------------------------------------------- submit side


def _mapping(value: str | dict[str, str], classes: list[str]) -> tuple[dict[str, str], str | None]:
    """The mapping for the snapshot's labels (a preset may name more labels than a snapshot has)."""
    preset = value if isinstance(value, str) else None
    parsed = parse_mapping(MAPPING_PRESETS[value] if isinstance(value, str) else value)  # checked by the model
    missing = [c for c in classes if c not in parsed]
    if missing:
        raise Invalid(f"params.mapping: no triple for labels {missing} of the snapshot (its labels: {classes})")
    extra = sorted(set(parsed) - set(classes))
    if extra and preset is None:
        raise Invalid(f"params.mapping: labels {extra} are not among the snapshot's labels {classes}")
    return format_mapping({c: parsed[c] for c in classes}), preset


def _snapshot(params: SnapshotTraining, ctx: SubmitContext) -> tuple[snapshot_service.SnapshotInfo, int, list[str]]:
    notes: list[str] = []
    if params.snapshot:
        try:
            info = snapshot_service.get_snapshot(params.snapshot, ctx.db)
        except NotFound:
            raise Invalid(f"params.snapshot: no snapshot {params.snapshot!r}") from None
        if params.project and params.project != info.project:
            raise Invalid(f"params.snapshot: {info.id} belongs to project {info.project!r}, not {params.project!r}")
        notes.append(f"training on snapshot {info.id} of project {info.project} ({info.n_frames} frames)")
    elif params.project:
        try:
            info = snapshot_service.create_snapshot(params.project, ctx.db, created_by=ctx.user_id)
        except NotFound:
            raise Invalid(f"params.project: no project {params.project!r}") from None
        notes.append(f"froze the consensus labels of project {info.project}: snapshot {info.id} "
                     f"({info.n_frames} frames, sha256 {info.content_hash[:12]}...)")
    else:
        raise Invalid("params: give a project (its labels are frozen into a new snapshot) or a snapshot id")
    with ctx.db.read() as session:
        project = get_project(session, info.project)
    if int(info.splits.get("train", 0)) < 2:
        raise Invalid(f"params.snapshot: {info.id} has {info.splits.get('train', 0)} training frames; at least 2 "
                      "are needed (label more frames or import more episodes)")
    if not int(info.splits.get("test", 0)):
        notes.append(f"note: snapshot {info.id} has no test frames (fewer than 3 episodes): no held-out accuracy")
    return info, int(project.id), notes  # type: ignore[arg-type]


def _base_prepare(params: SnapshotTraining, ctx: SubmitContext, **update: Any) -> Prepared:
    """The snapshot frozen or found, the mapping resolved for its labels; `update`: the kind's own additions."""
    info, project_id, notes = _snapshot(params, ctx)
    mapping, preset = _mapping(params.mapping, list(info.classes))
    out = params.model_copy(update={"project": info.project, "snapshot": info.id, "snapshot_hash": info.content_hash,
                                    "mapping": mapping, "mapping_preset": preset, **update})
    return Prepared(out, "cpu", project_id=project_id, snapshot_id=info.id, notes=notes)


def _models_file(settings: Any, name: str, what: str) -> Path:
    # Only a plain name: requests name things, they never give server paths.
    if "/" in name or "\\" in name or name.startswith(".") or not name.strip():
        raise Invalid(f"params.{what}: {name!r} must be a plain name of an entry in the data dir's {MODELS_DIR}/")
    return settings.data_dir / MODELS_DIR / name


def _lifted(data: Any, box: str, trainer: type[BaseModel], record: str | None = None) -> Any:
    """`data` with the trainer parameters given in one object, `box` (``train``, ``lora``: how earlier versions
    took them, and stored jobs still have them), moved to the top level, where they are fields; a name given
    both ways is refused. `record`: where an earlier CNN submission kept what the trainer got (checked then);
    it wins, except for its resolved weights path (the job's own pretrained_weights names that file)."""
    if not isinstance(data, Mapping) or not {box, record} & set(data):
        return data
    out = dict(data)
    given = out.pop(box, None)
    recorded = out.pop(record, None) if record else None
    if isinstance(recorded, Mapping):
        return {**out, **{k: v for k, v in recorded.items() if k != "pretrained_weights"}}
    if given is None:
        return out
    if not isinstance(given, Mapping):
        raise FieldError(box, f"must be an object of trainer parameters, got {given!r}")
    unknown = sorted(set(given) - set(trainer.model_fields))
    if unknown:
        raise FieldError(box, f"unknown trainer parameter(s) {unknown}")
    twice = sorted(set(given) & set(out))
    if twice:
        raise FieldError(twice[0], f"given twice: on its own and in params.{box}")
    return {**out, **given}


# the form's main fields in its order (project, snapshot and mapping have controls of their own)
CNN_MAIN = ("project", "snapshot", "mapping", "preset", "epochs", "patience", "batch_size", "lr", "image_size",
            "data_efficiency", "noise_robustness", "labels", "seed")


class CnnTraining(SnapshotTraining, TrainParams):
    """train-cnn: the paper's lightweight CNN; every TrainParams field is a parameter (the form shows the main
    ones and folds the rest under "More parameters")."""

    model_config = main_fields(*CNN_MAIN)
    trainer_object = ("train", TrainParams, "train_params")

    pretrained_weights: str | None = not_from_web(description="train-resnet18 only")

    def trainer_params(self, settings: Any) -> TrainParams:
        """What the trainer takes: this job's TrainParams fields, a weights file name resolved to its path."""
        fields = self.model_dump(include=set(TrainParams.model_fields))
        if self.pretrained_weights:
            fields["pretrained_weights"] = str(_models_file(settings, self.pretrained_weights, "pretrained_weights"))
        return TrainParams(**fields)


class ResnetTraining(CnnTraining):
    """train-resnet18: torchvision's ResNet-18, optionally from a local weights file."""

    model_config = main_fields(*CNN_MAIN, "pretrained_weights")

    pretrained_weights: str | None = Field(None, min_length=1, max_length=200,
                                           description=f"a torchvision ResNet-18 weights file under the data dir's "
                                                       f"{MODELS_DIR}/ (default: random init)")


def _prepare_cnn(kind: str):  # type: ignore[no-untyped-def]
    def prepare(params: CnnTraining, ctx: SubmitContext) -> Prepared:
        weights = params.pretrained_weights
        if weights and kind != "resnet18":
            raise Invalid("params.pretrained_weights: only train-resnet18 takes pretrained weights")
        if weights and not _models_file(ctx.settings, weights, "pretrained_weights").is_file():
            raise Invalid(f"params.pretrained_weights: no file {weights!r} in the data dir's {MODELS_DIR}/")
        if kind == "cnn" and params.image_size and params.image_size % 8:
            raise Invalid(f"params.image_size: the cnn needs a multiple of 8, got {params.image_size}")
        return _base_prepare(params, ctx)

    return prepare


# ------------------------------------------------------------------------------------------- worker side


def _load(params: SnapshotTraining, ctx: JobContext) -> tuple[snapshot_service.LoadedSnapshot, list[np.ndarray]]:
    snap = snapshot_service.load_snapshot(str(params.snapshot), ctx.db, ctx.settings)
    if snap.info.content_hash != (params.snapshot_hash or snap.info.content_hash):
        raise JobInputError(f"snapshot {snap.info.id}: its content hash changed since the job was submitted")
    n = len(snap.rows)
    ctx.progress(0.0, f"loading {n} frames of snapshot {snap.info.id} from the frames store")
    images: list[np.ndarray] = []
    for i, row in enumerate(snap.rows):
        if i % 200 == 0:
            ctx.check_stop()
            ctx.progress(0.02 * i / max(n, 1), "")
        try:
            images.append(np.array(snap.images[i]))  # writable: torch.from_numpy warns on read-only arrays
        except FileNotFoundError as exc:
            raise JobInputError(f"frame image missing from the frames store: {exc.filename} (episode "
                                f"{row.episode!r}, step {row.index} of snapshot {snap.info.id})") from None
        except OSError as exc:
            raise JobInputError(f"frame image of episode {row.episode!r}, step {row.index} cannot be read: "
                                f"{exc}") from None
    return snap, images


def _targets(snap: snapshot_service.LoadedSnapshot, labels: str) -> np.ndarray:
    if labels == "soft":
        return snap.soft_matrix()
    return np.array([snap.class_index[r.label] for r in snap.rows], dtype=np.int64)


def _scaled(ctx: JobContext, start: float, end: float):  # type: ignore[no-untyped-def]
    def report(fraction: float, message: str) -> None:
        ctx.progress(start + (end - start) * min(1.0, max(0.0, float(fraction))), message)

    return report


def _summary(folder: Path) -> dict[str, Any]:
    return summarize_metrics(read_manifest(folder, verify=False).metrics)


def _snapshot_ref(snap: snapshot_service.LoadedSnapshot) -> dict[str, Any]:
    return {"id": snap.info.id, "hash": snap.info.content_hash, "project": snap.info.project, "env": snap.info.env}


def _run_cnn(kind: str):  # type: ignore[no-untyped-def]
    def run(params: CnnTraining, ctx: JobContext) -> dict[str, Any]:
        from classifiers.training import LabelledFrames, train_classifier

        snap, images = _load(params, ctx)
        out = ctx.work_dir / "artifact"
        train_classifier(
            LabelledFrames(images, _targets(snap, params.labels), [r.split for r in snap.rows],
                           list(snap.info.classes), params.mapping), out,
            kind=kind, snapshot=_snapshot_ref(snap), params=params.trainer_params(ctx.settings), seed=params.seed,
            progress=_scaled(ctx, 0.02, 1.0), should_stop=ctx.should_stop, checkpoint_dir=ctx.checkpoint_dir,
        )
        ctx.add_artifact(out, name=f"{kind} · {snap.info.project} · {snap.info.id} · job {ctx.job_id}")
        return {"summary": _summary(out), "snapshot": snap.info.id}

    return run


# ------------------------------------------------------------------------------------------- VLM kinds


class VlmTraining(SnapshotTraining):
    """What both VLM kinds take: the model and where the job runs."""

    model: str | None = Field(None, min_length=1, max_length=200,
                              description=f"a model folder name under the data dir's {MODELS_DIR}/ (default: the "
                                          "worker's DASIP_VLM_PATH)")
    model_path: str | None = not_from_web(description="CLI only: a model folder or hub id on the worker")
    queue: Literal["auto", "gpu", "cpu"] = Field("auto", description="auto: the gpu queue when a GPU worker is up, "
                                                                     "else cpu")
    meanings: dict[str, str] | None = not_from_web(description="prompt meanings of the project's custom labels")


class FewshotTraining(VlmTraining):
    """fewshot-vlm: Qwen2.5-VL prompted with exemplar frames of each label."""

    image_size: int = Field(DEFAULT_IMAGE_SIZE, ge=28, le=1024)
    precision: Precision = Field("auto", description="fp32 on CPU; bf16 (fp16 where bf16 is missing) on GPU")
    shots: int = Field(3, ge=1, le=3, description="exemplar images per label")
    study_shots: study(int, 1, 3, paper=(1, 2, 3)) = Field(  # type: ignore[valid-type]
        None, description="also evaluate with 1, 2 and 3 exemplars per label (true) or the counts given")


LORA_MAIN = ("project", "snapshot", "mapping", "model", "queue", "epochs", "lr", "batch_size", "micro_batch_size",
             "max_steps", "image_size", "precision", "quantization", "checkpoint_every", "export_merged", "labels",
             "seed")


class LoraTraining(VlmTraining, LoraParams):
    """lora-vlm: Qwen2.5-VL with LoRA adapters; every LoraParams field is a parameter (the form shows the main
    ones and folds the rest under "More parameters"), plus the run's checkpoint interval and merged export."""

    model_config = main_fields(*LORA_MAIN)
    trainer_object = ("lora", LoraParams, None)

    checkpoint_every: int = Field(50, ge=1, le=10**6, description="optimizer steps between checkpoints")
    export_merged: bool = Field(False, description="also store base + adapter merged")

    def trainer_params(self) -> LoraParams:
        return LoraParams(**self.model_dump(include=set(LoraParams.model_fields)))


def _prepare_vlm(params: VlmTraining, ctx: SubmitContext, **update: Any) -> Prepared:
    if params.model:
        folder = _models_file(ctx.settings, params.model, "model")
        if not (folder / "config.json").is_file():
            raise Invalid(f"params.model: {params.model!r} is not a model folder (with config.json) in the data "
                          f"dir's {MODELS_DIR}/")
    prep = _base_prepare(params, ctx, **update)
    if params.queue == "auto":
        prep.queue = "gpu" if gpu_worker_alive(ctx.db, ctx.settings) else "cpu"
    else:
        prep.queue = params.queue
    prep.notes.append(f"runs on the {prep.queue} queue" + (" (no GPU worker is up)" if params.queue == "auto"
                                                            and prep.queue == "cpu" else ""))
    with ctx.db.read() as session:
        project = session.get(Project, prep.project_id)
        meanings = _meanings(project.labels if project else [])
    assert isinstance(prep.params, VlmTraining)
    prep.params = prep.params.model_copy(update={"meanings": meanings})
    return prep


def _meanings(labels: list[dict[str, Any]]) -> dict[str, str]:
    """Prompt meanings of custom labels; the paper's letters keep the paper's words (classifiers.vlm.prompt)."""
    default = {d["letter"]: d for d in DEFAULT_LABELS}
    out = {}
    for item in labels:
        if default.get(item["letter"]) == item:
            continue
        out[item["letter"]] = (item.get("name") or item["letter"]).strip()
    return out


def _model_source(params: VlmTraining, ctx: JobContext) -> str:
    if params.model_path:
        return params.model_path
    if params.model:
        return str(ctx.settings.data_dir / MODELS_DIR / params.model)
    env = ctx.settings.vlm_path or os.environ.get("DASIP_VLM_PATH")
    if env:
        return env
    raise JobInputError(f"no VLM model on worker {ctx.worker_id}: set DASIP_VLM_PATH there, or name a model folder "
                        f"of the data dir's {MODELS_DIR}/ in params.model")


def _device(ctx: JobContext) -> str:
    import torch

    if torch.cuda.is_available():
        ctx.log(f"worker {ctx.worker_id}: CUDA device {torch.cuda.get_device_name(0)}")
        return "cuda"
    ctx.log(f"no CUDA on worker {ctx.worker_id}: the VLM runs unquantised (float32) on the CPU, which is slow",
            "warn")
    return "cpu"


def _run_fewshot(params: FewshotTraining, ctx: JobContext) -> dict[str, Any]:
    from classifiers.data import LabelledFrames
    from classifiers.vlm.fewshot import build_fewshot

    snap, images = _load(params, ctx)
    device = _device(ctx)
    out = ctx.work_dir / "artifact"
    build_fewshot(
        LabelledFrames(images, _targets(snap, params.labels), [r.split for r in snap.rows],
                       list(snap.info.classes), params.mapping, agreement=[r.agreement for r in snap.rows],
                       episodes=[r.episode for r in snap.rows]), out,
        shots=params.shots, model_path=_model_source(params, ctx), meanings=params.meanings or None,
        image_size=params.image_size, snapshot=_snapshot_ref(snap), device=device,
        precision=params.precision, study_shots=tuple(params.study_shots or ()),  # type: ignore[arg-type]
        progress=_scaled(ctx, 0.02, 1.0), should_stop=ctx.should_stop,
    )
    ctx.add_artifact(out, name=f"fewshot-vlm ({params.shots} shots) · {snap.info.project} · {snap.info.id} · "
                               f"job {ctx.job_id}")
    return {"summary": _summary(out), "snapshot": snap.info.id}


def _run_lora(params: LoraTraining, ctx: JobContext) -> dict[str, Any]:
    from classifiers.data import LabelledFrames
    from classifiers.vlm.lora import train_lora

    snap, images = _load(params, ctx)
    device = _device(ctx)
    lora = params.trainer_params()
    if device == "cpu" and lora.quantization != "none":
        ctx.log(f"quantization {lora.quantization!r} needs CUDA: training unquantised on the CPU", "warn")
    out = ctx.work_dir / "artifact"
    train_lora(
        LabelledFrames(images, _targets(snap, params.labels), [r.split for r in snap.rows],
                       list(snap.info.classes), params.mapping), out,
        model_path=_model_source(params, ctx), snapshot=_snapshot_ref(snap),
        meanings=params.meanings or None, device=device, progress=_scaled(ctx, 0.02, 1.0),
        should_stop=ctx.should_stop, checkpoint_dir=ctx.checkpoint_dir,
        checkpoint_every=params.checkpoint_every, export_merged=params.export_merged, params=lora,
    )
    ctx.add_artifact(out, name=f"lora-vlm · {snap.info.project} · {snap.info.id} · job {ctx.job_id}")
    return {"summary": _summary(out), "snapshot": snap.info.id}


# ------------------------------------------------------------------------------------------- registration

TRAIN_CNN = JobKind(
    name="train-cnn", title="CNN difficulty classifier",
    description="The paper's lightweight CNN (32x32 input) trained on a label snapshot.",
    config=CnnTraining, prepare=_prepare_cnn("cnn"), runner=_run_cnn("cnn"), produces_artifacts=True,
)
TRAIN_RESNET18 = JobKind(
    name="train-resnet18", title="ResNet-18 difficulty classifier",
    description="torchvision ResNet-18 (96x96 input, random init unless a local weights file is named).",
    config=ResnetTraining, prepare=_prepare_cnn("resnet18"), runner=_run_cnn("resnet18"), produces_artifacts=True,
)
FEWSHOT_VLM = JobKind(
    name="fewshot-vlm", title="Few-shot VLM classifier",
    description="Qwen2.5-VL prompted with 1-3 exemplar frames per label from the snapshot; constrained scoring.",
    config=FewshotTraining, prepare=_prepare_vlm, runner=_run_fewshot, queue="gpu", produces_artifacts=True,
)
LORA_VLM = JobKind(
    name="lora-vlm", title="LoRA fine-tuned VLM classifier",
    description="Qwen2.5-VL with LoRA adapters (language rank 16, vision rank 8) fine-tuned on the snapshot.",
    config=LoraTraining, prepare=_prepare_vlm, runner=_run_lora, queue="gpu", produces_artifacts=True,
)
