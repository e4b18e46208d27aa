"""Classifier training jobs: train-cnn, train-resnet18 (classifiers.training), fewshot-vlm and lora-vlm
(classifiers.vlm). Each trains on a label snapshot and hands one artifact to the registry.

Submitting checks everything that can be checked without training: the project or snapshot (a job started from
a project freezes its current consensus labels into a snapshot right then, so every attempt of the job sees
the same labels), the mapping (a preset or label -> triple, parsed with policy.triple.parse_mapping and covering
every class), the trainer's parameters and, for the VLM kinds, the model folder when one is named.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from app.jobs.context import JobContext
from app.jobs.registry import JobKind, Param, Prepared, SubmitContext, parse_mapping_param
from app.jobs.service import gpu_worker_alive
from app.models import Project
from app.services import snapshots as snapshot_service
from app.services.artifacts import summarize_metrics
from app.services.errors import Invalid, NotFound
from app.services.projects import DEFAULT_LABELS, get_project
from classifiers.artifact import read_manifest

# The trainers (classifiers.training, classifiers.vlm: torch, transformers) are imported inside the runners.

MAPPING_HELP = "label -> triple: a preset (paper, paper-3level) or an object like {\"I\": \"1:euler:ode:none\"}"
MODELS_DIR = "models"  # under the data dir: model folders (VLMs) and weight files (ResNet-18) jobs may name


class JobInputError(ValueError):
    """A job's input that turned out unusable on the worker (a frame file gone, no model folder there)."""


def _common() -> tuple[Param, ...]:
    return (
        Param("project", "project", help="project name: its current consensus labels are frozen into a snapshot"),
        Param("snapshot", "snapshot", help="train on this snapshot (snap-...) instead of a new one"),
        Param("mapping", "mapping", default="paper", help=MAPPING_HELP),
        Param("labels", "choice", default="soft", choices=("soft", "hard"),
              help="soft: the vote distribution of each frame; hard: its consensus label"),
        Param("seed", "int", default=0, minimum=0, maximum=2**31 - 1),
    )


# ------------------------------------------------------------------------------------------- submit side


def _mapping(value: Any, classes: list[str]) -> tuple[dict[str, str], str | None]:
    from policy.triple import format_mapping

    parsed, preset = parse_mapping_param(value)
    missing = [c for c in classes if c not in parsed]
    if missing:
        raise Invalid(f"params.mapping: no triple for labels {missing} of the snapshot (its labels: {classes})")
    extra = sorted(set(parsed) - set(classes))
    if extra and preset is None:
        raise Invalid(f"params.mapping: labels {extra} are not among the snapshot's labels {classes}")
    return format_mapping({c: parsed[c] for c in classes}), preset


def _snapshot(params: dict[str, Any], ctx: SubmitContext) -> tuple[snapshot_service.SnapshotInfo, int, list[str]]:
    notes: list[str] = []
    if params.get("snapshot"):
        try:
            info = snapshot_service.get_snapshot(params["snapshot"], ctx.db)
        except NotFound:
            raise Invalid(f"params.snapshot: no snapshot {params['snapshot']!r}") from None
        if params.get("project") and params["project"] != info.project:
            raise Invalid(f"params.snapshot: {info.id} belongs to project {info.project!r}, not {params['project']!r}")
        notes.append(f"training on snapshot {info.id} of project {info.project} ({info.n_frames} frames)")
    elif params.get("project"):
        try:
            info = snapshot_service.create_snapshot(params["project"], ctx.db, created_by=ctx.user_id)
        except NotFound:
            raise Invalid(f"params.project: no project {params['project']!r}") from None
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


def _base_prepare(params: dict[str, Any], ctx: SubmitContext) -> tuple[dict[str, Any], Prepared]:
    info, project_id, notes = _snapshot(params, ctx)
    mapping, preset = _mapping(params["mapping"], list(info.classes))
    out = dict(params)
    out.update({"project": info.project, "snapshot": info.id, "snapshot_hash": info.content_hash,
                "mapping": mapping, "mapping_preset": preset})
    return out, Prepared(out, "cpu", project_id=project_id, snapshot_id=info.id, notes=notes)


def _models_file(settings: Any, name: str, what: str) -> Path:
    # Only a plain name: requests name things, they never give server paths.
    if "/" in name or "\\" in name or name.startswith(".") or not name.strip():
        raise Invalid(f"params.{what}: {name!r} must be a plain name of an entry in the data dir's {MODELS_DIR}/")
    return settings.data_dir / MODELS_DIR / name


CNN_FIELDS = ("epochs", "patience", "batch_size", "lr", "image_size", "data_efficiency", "noise_robustness")


def _cnn_params(kind: str) -> tuple[Param, ...]:
    extra: tuple[Param, ...] = ()
    if kind == "resnet18":
        extra = (Param("pretrained_weights", "str",
                       help=f"a torchvision ResNet-18 weights file under the data dir's {MODELS_DIR}/ (default: "
                            "random init)"),)
    return (
        *_common(),
        Param("epochs", "int", default=100, minimum=1, maximum=10000),
        Param("patience", "int", default=15, minimum=0, maximum=10000, help="early stopping on the val loss"),
        Param("batch_size", "int", default=64, minimum=2, maximum=4096),
        Param("lr", "float", default=1e-3, minimum=1e-8, maximum=10.0),
        Param("image_size", "int", default=None, nullable=True, minimum=8, maximum=1024,
              help="input side (default 32 for the CNN, 96 for ResNet-18)"),
        Param("data_efficiency", "int-list-or-bool", default=False, minimum=2,
              help="also train on 100, 200, 300, 500, 2000 images (true) or the sizes given"),
        Param("noise_robustness", "float-list-or-bool", default=False, minimum=0,
              help="also test with Gaussian noise sigma 0, 0.05, 0.15, 0.30, 2.0 (true) or the sigmas given"),
        *extra,
        Param("train", "object", default={}, form=False,
              help="any other training parameter of classifiers.training.TrainParams (augment, class_weighting, ...)"),
    )


def _train_params(params: dict[str, Any]) -> dict[str, Any]:
    train = dict(params.get("train") or {})
    clash = sorted(set(train) & set(CNN_FIELDS + ("pretrained_weights",)))
    if clash:
        raise Invalid(f"params.train: {clash} are parameters of their own (params.{clash[0]}), not of train")
    for name in CNN_FIELDS:
        if name in params:
            train[name] = params[name]
    if train.get("data_efficiency") is False:
        train["data_efficiency"] = None
    if train.get("noise_robustness") is False:
        train["noise_robustness"] = None
    return train


def _prepare_cnn(kind: str):  # type: ignore[no-untyped-def]
    def prepare(params: dict[str, Any], ctx: SubmitContext) -> Prepared:
        out, prep = _base_prepare(params, ctx)
        train = _train_params(out)
        if out.get("pretrained_weights"):
            path = _models_file(ctx.settings, out["pretrained_weights"], "pretrained_weights")
            if not path.is_file():
                raise Invalid(f"params.pretrained_weights: no file {out['pretrained_weights']!r} in the data dir's "
                              f"{MODELS_DIR}/")
            train["pretrained_weights"] = str(path)
        if kind == "cnn" and train.get("image_size") and train["image_size"] % 8:
            raise Invalid(f"params.image_size: the cnn needs a multiple of 8, got {train['image_size']}")
        extra = set(train) - set(CNN_FIELDS)
        if extra:  # only then: classifiers.training imports torch, which a web process need not load for this
            from classifiers.training import TrainingError, TrainParams

            try:
                checked = TrainParams.from_mapping(train).to_dict()
            except TrainingError as exc:
                raise Invalid(str(exc)) from None
            train = {k: v for k, v in checked.items() if k in train}  # what was asked, checked
        out["train"] = train
        for name in CNN_FIELDS:
            out.pop(name, None)
        out.pop("pretrained_weights", None)
        prep.params = out
        return prep

    return prepare


# ------------------------------------------------------------------------------------------- worker side


def _load(params: dict[str, Any], ctx: JobContext) -> tuple[snapshot_service.LoadedSnapshot, list[np.ndarray]]:
    snap = snapshot_service.load_snapshot(params["snapshot"], ctx.db, ctx.settings)
    if snap.info.content_hash != params.get("snapshot_hash", snap.info.content_hash):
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
    def run(params: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        from classifiers.training import LabelledFrames, train_classifier

        snap, images = _load(params, ctx)
        out = ctx.work_dir / "artifact"
        train_classifier(
            LabelledFrames(images, _targets(snap, params["labels"]), [r.split for r in snap.rows],
                           list(snap.info.classes), params["mapping"]), out,
            kind=kind, snapshot=_snapshot_ref(snap), params=params.get("train") or {},
            seed=int(params["seed"]), progress=_scaled(ctx, 0.02, 1.0), should_stop=ctx.should_stop,
            checkpoint_dir=ctx.checkpoint_dir,
        )
        ctx.add_artifact(out, name=f"{kind} · {snap.info.project} · {snap.info.id} · job {ctx.job_id}")
        return {"summary": _summary(out), "snapshot": snap.info.id}

    return run


# ------------------------------------------------------------------------------------------- VLM kinds


def _vlm_common() -> tuple[Param, ...]:
    return (
        Param("model", "str", help=f"a model folder name under the data dir's {MODELS_DIR}/ (default: the "
                                   "worker's DASIP_VLM_PATH)"),
        Param("model_path", "str", api=False, form=False, help="CLI only: a model folder or hub id on the worker"),
        Param("queue", "choice", default="auto", choices=("auto", "gpu", "cpu"),
              help="auto: the gpu queue when a GPU worker is up, else cpu"),
        Param("image_size", "int", default=224, minimum=28, maximum=1024),
        Param("precision", "choice", default="auto", choices=("auto", "fp32", "fp16", "bf16")),
    )


def _prepare_vlm(params: dict[str, Any], ctx: SubmitContext) -> tuple[dict[str, Any], Prepared]:
    out, prep = _base_prepare(params, ctx)
    if out.get("model"):
        folder = _models_file(ctx.settings, out["model"], "model")
        if not (folder / "config.json").is_file():
            raise Invalid(f"params.model: {out['model']!r} is not a model folder (with config.json) in the data "
                          f"dir's {MODELS_DIR}/")
    if out["queue"] == "auto":
        prep.queue = "gpu" if gpu_worker_alive(ctx.db, ctx.settings) else "cpu"
    else:
        prep.queue = out["queue"]
    prep.notes.append(f"runs on the {prep.queue} queue" + (" (no GPU worker is up)" if out["queue"] == "auto"
                                                            and prep.queue == "cpu" else ""))
    with ctx.db.read() as session:
        project = session.get(Project, prep.project_id)
        out["meanings"] = _meanings(project.labels if project else [])
    return out, prep


def _meanings(labels: list[dict[str, Any]]) -> dict[str, str]:
    """Prompt meanings of custom labels; the paper's letters keep the paper's words (classifiers.vlm.prompt)."""
    default = {d["letter"]: d for d in DEFAULT_LABELS}
    out = {}
    for item in labels:
        if default.get(item["letter"]) == item:
            continue
        out[item["letter"]] = (item.get("name") or item["letter"]).strip()
    return out


def _model_source(params: dict[str, Any], ctx: JobContext) -> str:
    if params.get("model_path"):
        return str(params["model_path"])
    if params.get("model"):
        return str(ctx.settings.data_dir / MODELS_DIR / params["model"])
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


def _prepare_fewshot(params: dict[str, Any], ctx: SubmitContext) -> Prepared:
    out, prep = _prepare_vlm(params, ctx)
    if out["study_shots"] is True:
        out["study_shots"] = [1, 2, 3]
    elif out["study_shots"] is False:
        out["study_shots"] = []
    prep.params = out
    return prep


def _run_fewshot(params: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
    from classifiers.data import LabelledFrames
    from classifiers.vlm.fewshot import build_fewshot

    snap, images = _load(params, ctx)
    device = _device(ctx)
    out = ctx.work_dir / "artifact"
    build_fewshot(
        LabelledFrames(images, _targets(snap, params["labels"]), [r.split for r in snap.rows],
                       list(snap.info.classes), params["mapping"], agreement=[r.agreement for r in snap.rows],
                       episodes=[r.episode for r in snap.rows]), out,
        shots=int(params["shots"]), model_path=_model_source(params, ctx), meanings=params.get("meanings") or None,
        image_size=int(params["image_size"]), snapshot=_snapshot_ref(snap), device=device,
        precision=params["precision"], study_shots=tuple(params.get("study_shots") or ()),
        progress=_scaled(ctx, 0.02, 1.0), should_stop=ctx.should_stop,
    )
    ctx.add_artifact(out, name=f"fewshot-vlm ({params['shots']} shots) · {snap.info.project} · {snap.info.id} · "
                               f"job {ctx.job_id}")
    return {"summary": _summary(out), "snapshot": snap.info.id}


LORA_FIELDS = ("epochs", "lr", "batch_size", "micro_batch_size", "max_steps", "quantization", "image_size",
               "precision")


def _lora_overrides(params: dict[str, Any]) -> dict[str, Any]:
    extra = dict(params.get("lora") or {})
    clash = sorted(set(extra) & set(LORA_FIELDS + ("seed",)))
    if clash:
        raise Invalid(f"params.lora: {clash} are parameters of their own (params.{clash[0]}), not of lora")
    extra.update({k: params[k] for k in LORA_FIELDS if k in params})
    extra["seed"] = params["seed"]
    return extra


def _prepare_lora(params: dict[str, Any], ctx: SubmitContext) -> Prepared:
    from dataclasses import asdict

    from classifiers.vlm.errors import VLMError
    from classifiers.vlm.lora import LoraParams

    out, prep = _prepare_vlm(params, ctx)
    overrides = _lora_overrides(out)
    unknown = sorted(set(overrides) - set(asdict(LoraParams())))
    if unknown:
        raise Invalid(f"params.lora: unknown LoRA parameter(s) {unknown}")
    try:
        LoraParams(**overrides).check()
    except (VLMError, TypeError, ValueError) as exc:
        raise Invalid(f"params: {exc}") from None
    prep.params = out
    return prep


def _run_lora(params: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
    from classifiers.data import LabelledFrames
    from classifiers.vlm.lora import train_lora

    snap, images = _load(params, ctx)
    device = _device(ctx)
    overrides = _lora_overrides(params)
    if device == "cpu" and overrides.get("quantization", "none") != "none":
        ctx.log(f"quantization {overrides['quantization']!r} needs CUDA: training unquantised on the CPU", "warn")
    out = ctx.work_dir / "artifact"
    train_lora(
        LabelledFrames(images, _targets(snap, params["labels"]), [r.split for r in snap.rows],
                       list(snap.info.classes), params["mapping"]), out,
        model_path=_model_source(params, ctx), snapshot=_snapshot_ref(snap),
        meanings=params.get("meanings") or None, device=device, progress=_scaled(ctx, 0.02, 1.0),
        should_stop=ctx.should_stop, checkpoint_dir=ctx.checkpoint_dir,
        checkpoint_every=int(params["checkpoint_every"]), export_merged=bool(params["export_merged"]), **overrides,
    )
    ctx.add_artifact(out, name=f"lora-vlm · {snap.info.project} · {snap.info.id} · job {ctx.job_id}")
    return {"summary": _summary(out), "snapshot": snap.info.id}


# ------------------------------------------------------------------------------------------- registration

TRAIN_CNN = JobKind(
    name="train-cnn", title="CNN difficulty classifier",
    description="The paper's lightweight CNN (32x32 input) trained on a label snapshot.",
    params=_cnn_params("cnn"), prepare=_prepare_cnn("cnn"), runner=_run_cnn("cnn"), produces_artifacts=True,
)
TRAIN_RESNET18 = JobKind(
    name="train-resnet18", title="ResNet-18 difficulty classifier",
    description="torchvision ResNet-18 (96x96 input, random init unless a local weights file is named).",
    params=_cnn_params("resnet18"), prepare=_prepare_cnn("resnet18"), runner=_run_cnn("resnet18"),
    produces_artifacts=True,
)
FEWSHOT_VLM = JobKind(
    name="fewshot-vlm", title="Few-shot VLM classifier",
    description="Qwen2.5-VL prompted with 1-3 exemplar frames per label from the snapshot; constrained scoring.",
    params=(*_common(), *_vlm_common(),
            Param("shots", "int", default=3, minimum=1, maximum=3, help="exemplar images per label"),
            Param("study_shots", "int-list-or-bool", default=False, minimum=1, maximum=3,
                  help="also evaluate with 1, 2 and 3 exemplars per label (true) or the counts given")),
    prepare=_prepare_fewshot, runner=_run_fewshot, queue="gpu", produces_artifacts=True,
)
LORA_VLM = JobKind(
    name="lora-vlm", title="LoRA fine-tuned VLM classifier",
    description="Qwen2.5-VL with LoRA adapters (language rank 16, vision rank 8) fine-tuned on the snapshot.",
    params=(*_common(), *_vlm_common(),
            Param("epochs", "int", default=12, minimum=1, maximum=1000),
            Param("lr", "float", default=2e-5, minimum=1e-9, maximum=1.0),
            Param("batch_size", "int", default=32, minimum=1, maximum=4096, help="effective, by accumulation"),
            Param("micro_batch_size", "int", default=4, minimum=1, maximum=512),
            Param("max_steps", "int", default=None, nullable=True, minimum=1, help="stop after this many steps"),
            Param("quantization", "choice", default="none", choices=("none", "8bit", "nf4"),
                  help="bitsandbytes, only on a CUDA worker"),
            Param("checkpoint_every", "int", default=50, minimum=1, help="optimizer steps between checkpoints"),
            Param("export_merged", "bool", default=False, help="also store base + adapter merged"),
            Param("lora", "object", default={}, form=False,
                  help="other classifiers.vlm.lora.LoraParams fields (rank, alpha, vision_rank, ...)")),
    prepare=_prepare_lora, runner=_run_lora, queue="gpu", produces_artifacts=True,
)
