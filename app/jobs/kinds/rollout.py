"""The ``rollout`` and ``calibrate`` job kinds: policy.runtime.run_rollouts / calibrate on a worker.

A job's params are the runtime's configuration model (policy.runtime.config: RolloutConfig, CalibrationConfig)
plus what the job resolves: the policy checkpoint by its registry id (app.services.policies) and classifier
artifacts by their artifact ids. Submission validates the model and then runs the runtime's own check of the
settings against the checkpoint's config and the artifacts' manifests (plan_run: tasks, labels covered by a
given mapping, escalated labels, the execution horizon), so a bad request is a 422 naming ``params.<name>``
before anything runs (no torch is imported in the web process for that). The runner loads the verified
folders and reports progress after every episode; ``should_stop`` is checked before every control step, so a
cancel stops within one step.

Outputs (app.services.rollouts): ``rollouts/<job id>/`` with the result JSON/CSV, the plots, the videos and the
page's ``view.json``, renamed there as the runner's last step. Stored results name the checkpoint and the
classifiers by id, never by server path.

A calibrate job writes the chosen mapping as a new mapping version into the registry's copy of the artifact
(``artifacts/<id>/manifest.json`` through classifiers.artifact.update_mapping: only the manifest changes, so the
sha256 of every other file it lists still holds) and updates the registry row's ``mapping_version`` in the same
database transaction, which also serialises two calibrations of one artifact.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import AfterValidator, Field, model_validator
from sqlmodel import select

from app.core.files import write_json_atomic
from app.jobs.context import JobContext
from app.jobs.registry import JobKind, Prepared, SubmitContext, not_from_web
from app.jobs.shards import ChildSpec, parent_checkpoint, run_children, write_output
from app.models import Artifact
from app.services import rollouts as store
from app.services.artifacts import ARTIFACT_ID_RE, artifact_folder
from app.services.errors import Invalid, NotFound
from app.services.policies import get_policy, policy_folder
from app.services.rollout_plan import PlannedMode, PlannedRun
from classifiers.artifact import ArtifactError, load_artifact, read_manifest, update_mapping
from policy.runtime.config import (
    CalibrationConfig,
    CheckpointInfo,
    ClassifierInfo,
    RolloutConfig,
    RunPlan,
    RunSettings,
    plan_run,
)
from policy.runtime.errors import RuntimeConfigError
from policy.vocab import TASKS, Task

# policy.runtime.config imports no torch; the rest of policy.runtime (torch) is imported inside the runners
# only: submission runs in the web process.


def _artifact_id(value: str) -> str:
    if not ARTIFACT_ID_RE.match(value):
        raise ValueError(f"{value!r} is not an artifact id (art-...)")
    return value


ArtifactId = Annotated[str, AfterValidator(_artifact_id)]
PolicyId = Annotated[str, Field(min_length=1, max_length=200)]
S = TypeVar("S", bound=RunSettings)
POLICY_HELP = "policy checkpoint id (pol-... or repo-...; GET /api/policies)"
MAX_SHARDS = 64
SHARDS_HELP = ("split the run into this many shards (env seeds x inference seeds), each a job any worker takes; "
               "1: one job")
ENV_HELP = "the task (default: the checkpoint's)"


class RolloutJob(RolloutConfig):
    """A rollout job: the rollout's settings plus the checkpoint and classifiers it names by id."""

    policy: PolicyId = Field(description=POLICY_HELP)
    classifiers: list[ArtifactId] = Field([], max_length=20,
                                          description="classifier artifact ids (art-...), one adaptive mode each")
    env: Task | None = Field(None, description=ENV_HELP)
    video: bool = Field(False, description="episode videos with label and triple drawn")
    video_episodes: int | None = Field(2, ge=0, le=10000,
                                       description="videos per mode (first inference seed); empty: all")
    classifier_names: list[str] | None = not_from_web(description="the classifiers' names in the results")
    shards: int = Field(1, ge=1, le=MAX_SHARDS, description=SHARDS_HELP)

    @model_validator(mode="before")
    @classmethod
    def _one_video_setting(cls, data: Any) -> Any:
        """Asking for N videos per mode without naming `video` turns videos on (0: off), so the number alone is
        the one setting and never records none in silence (a stored job names both and keeps them)."""
        if isinstance(data, dict) and "video" not in data and "video_episodes" in data:
            return {**data, "video": data["video_episodes"] != 0}
        return data


class CalibrateJob(CalibrationConfig):
    """A calibrate job: the calibration's settings plus the checkpoint and the artifact it names by id."""

    policy: PolicyId = Field(description=POLICY_HELP)
    classifier: ArtifactId = Field(description="the artifact id whose mapping is calibrated")
    env: Task | None = Field(None, description=ENV_HELP)
    dry_run: bool = Field(False, description="do not write the mapping into the artifact")
    classifier_name: str | None = not_from_web(description="the classifier's name in the evidence")
    shards: int = Field(1, ge=1, le=MAX_SHARDS, description=SHARDS_HELP)


class RolloutShard(RolloutJob):
    """One shard of a sharded rollout job (app/jobs/shards.py): its seeds, its phase, the pooled references."""

    phase: Literal["base", "derived"] = "base"
    references: dict[str, dict[str, Any]] | None = Field(None, json_schema_extra={"form": False})


class CalibrateShard(CalibrateJob):
    """One shard of one validation run of a sharded calibrate job: its seeds, the run's mapping and verdict."""

    run_mapping: dict[str, str] = Field(default_factory=dict, json_schema_extra={"form": False})
    need: int | None = Field(None, ge=0, description="successes of the whole run that pass (None: every episode)")
    total: int = Field(1, ge=1, description="episodes of the whole run")
    run_id: str = Field("run", max_length=40, pattern=r"^[\w\-]+$")


def _settings(params: RunSettings, model: type[S]) -> S:
    """The runtime's configuration inside a job's params (the job's own fields left out)."""
    return model(**params.model_dump(include=set(model.model_fields)))


# ------------------------------------------------------------------------------------------- submit side


def _policy(policy_id: str, ctx: SubmitContext) -> dict[str, Any]:
    try:
        return get_policy(ctx.db, ctx.settings, policy_id)
    except NotFound:
        raise Invalid(f"params.policy: no policy checkpoint {policy_id!r} (see GET /api/policies)") from None


def _artifact(ctx: SubmitContext, art_id: str, where: str) -> tuple[Artifact, Any]:
    with ctx.db.read() as session:
        row = session.get(Artifact, art_id)
    if row is None:
        raise Invalid(f"{where}: no artifact {art_id!r}")
    try:
        manifest = read_manifest(artifact_folder(ctx.db, ctx.settings, art_id), verify=False)
    except (ArtifactError, NotFound) as exc:
        raise Invalid(f"{where}: artifact {art_id} cannot be read ({exc})") from None
    return row, manifest


def _names(rows: list[Artifact]) -> list[str]:
    """Names the results use for the classifiers: kind plus a short id (unique, letters/digits/-)."""
    out: list[str] = []
    for row in rows:
        base = f"{row.kind}-{row.id[4:10]}"
        name, i = base, 2
        while name in out:
            name, i = f"{base}-{i}", i + 1
        out.append(name)
    return out


def _env(env: str | None, pol: dict[str, Any]) -> str:
    task = (pol.get("config") or {}).get("task")
    env = env or task
    if env not in TASKS:
        raise Invalid(f"params.env: choose one of {', '.join(TASKS)} (the checkpoint says {task!r})")
    return env


def _plan(cfg: RunSettings, infos: list[ClassifierInfo], pol: dict[str, Any], **kw: Any) -> RunPlan:
    """The runtime's own check of the settings against the checkpoint and the classifiers (policy.runtime.
    config.plan_run, plain data: nothing is loaded), as a 422 naming the parameter."""
    try:
        return plan_run(cfg, infos, CheckpointInfo.of(pol.get("config") or {}), **kw)
    except RuntimeConfigError as exc:
        raise Invalid(f"params.{exc}") from None


def _resolve_rollout(params: RolloutJob, ctx: SubmitContext) -> tuple[RolloutJob, RunPlan, dict[str, Any], list[Any]]:
    """The params with the task and the classifiers' names filled in, the checked plan, the checkpoint's entry
    and the artifacts' manifests."""
    pol = _policy(params.policy, ctx)
    ids = list(params.classifiers)
    if len(set(ids)) != len(ids):
        raise Invalid("params.classifiers: an artifact is named twice")
    found = [_artifact(ctx, a, f"params.classifiers[{i}]") for i, a in enumerate(ids)]
    names = _names([row for row, _ in found])
    out = params.model_copy(update={"env": _env(params.env, pol), "classifier_names": names})
    plan = _plan(out, [ClassifierInfo(n, tuple(m.classes), dict(m.mapping), m.env or "", a)
                       for n, a, (_, m) in zip(names, ids, found, strict=True)], pol)
    return out, plan, pol, [m for _, m in found]


def _prepare_rollout(params: RolloutJob, ctx: SubmitContext) -> Prepared:
    out, _, pol, _ = _resolve_rollout(params, ctx)
    pairs = zip(out.classifier_names or [], out.classifiers, strict=True)
    notes = [f"policy {pol['id']} ({pol.get('name')}), {out.env}, classifiers "
             f"{', '.join(f'{n}={a}' for n, a in pairs) or 'none'}"]
    return Prepared(out, "cpu", notes=notes)


def planned_rollout(params: RolloutJob, ctx: SubmitContext) -> PlannedRun:
    """A rollout's params as the plain plan the run-time estimate needs (the same checks as a submission)."""
    out, plan, pol, manifests = _resolve_rollout(params, ctx)
    by_name = dict(zip(out.classifier_names or [], out.classifiers, strict=True))
    cfg = pol.get("config") or {}
    action_steps = out.action_steps or int(cfg.get("n_action_steps") or 8)
    modes = []
    for m in plan.modes:
        ref = (m.reference or "").partition(":")[2] if (m.reference or "").startswith("adaptive:") else None
        clf = m.classifier if m.kind == "adaptive" else ref
        mapping = plan.clf_mappings.get(clf or "", plan.run_mapping)
        triple = plan.max_triple if m.kind == "max" else m.triple
        labelled = triple is None
        modes.append(PlannedMode(
            m.name, m.kind, m.title, nfe=None if labelled else triple.nfe,
            mapping={k: t.nfe for k, t in mapping.items()} if labelled else None,
            mapping_key=json.dumps({k: str(t) for k, t in sorted(mapping.items())}) if labelled else None,
            artifact=by_name.get(clf or "")))
    metrics = {a: man.metrics for a, man in zip(out.classifiers, manifests, strict=True)}
    videos = 0 if not out.video else (out.episodes if out.video_episodes is None else out.video_episodes)
    return PlannedRun(policy=pol["id"], task=out.env or "pusht", modes=modes, episodes=out.episodes,
                      inference_seeds=len(out.inference_seeds), action_steps=action_steps,
                      max_steps=out.max_steps, videos=videos, artifacts=metrics)


def _prepare_calibrate(params: CalibrateJob, ctx: SubmitContext) -> Prepared:
    pol = _policy(params.policy, ctx)
    row, manifest = _artifact(ctx, params.classifier, "params.classifier")
    name = _names([row])[0]
    out = params.model_copy(update={"env": _env(params.env, pol), "classifier_name": name})
    _plan(out, [ClassifierInfo(name, tuple(manifest.classes), dict(manifest.mapping), manifest.env or "", row.id)],
          pol, modes="max", classifier_field="classifier")
    notes = [f"calibrating artifact {row.id} (mapping version {row.mapping_version}) with policy {pol['id']} on "
             f"{out.env} validation seeds {out.seed}..{out.seed + out.episodes - 1}"]
    return Prepared(out, "cpu", project_id=row.project_id, notes=notes)


# ------------------------------------------------------------------------------------------- worker side


def _load_policy_folder(ctx: JobContext, policy_id: str) -> Path:
    return policy_folder(ctx.db, ctx.settings, policy_id, verify=True)


def _load_classifier(ctx: JobContext, art_id: str, name: str) -> Any:
    from policy.runtime import ClassifierSpec

    folder = artifact_folder(ctx.db, ctx.settings, art_id)
    manifest = read_manifest(folder)  # every file's sha256: a damaged artifact is an error naming it
    ctx.log(f"classifier {name}: artifact {art_id} ({manifest.kind}, mapping version {manifest.mapping_version})")
    return ClassifierSpec(name, load_artifact(folder), dict(manifest.mapping), source=art_id, kind=manifest.kind,
                          env=manifest.env,
                          info={"artifact": art_id, "mapping_version": manifest.mapping_version,
                                "snapshot": manifest.snapshot})


def _scrub(result: dict[str, Any], policy_id: str) -> dict[str, Any]:
    """The stored result names the checkpoint by id and keeps no server paths."""
    result["checkpoint"]["path"] = None
    result["checkpoint"]["policy"] = policy_id
    result["config"]["ckpt"] = policy_id
    result["config"]["video_dir"] = None
    result["video_dir"] = None
    return result


def _view(result: dict[str, Any], params: RolloutJob, policy_id: str, out: Path) -> dict[str, Any]:
    from policy.runtime import (
        frontier_table,
        plot_compute_along_episode,
        plot_success_vs_compute,
        success_table,
        time_table,
    )

    plots_dir = out / "plots"
    plots_dir.mkdir(parents=True, exist_ok=True)
    plots = [{"title": "Success vs compute, every mode", "kind": "scatter", "mode": None,
              "file": str(plot_success_vs_compute(result, plots_dir / "success_vs_compute.png").relative_to(out))}]
    seed, sample_seed = result["seeds"]["env"][0], result["seeds"]["sample_seeds"][0]
    for i, name in enumerate(result["order"]):
        path = plot_compute_along_episode(result, name, seed, plots_dir / f"compute_{i}.png", sample_seed)
        plots.append({"title": f"NFE per control step, {result['modes'][name]['title']}, episode seed {seed}",
                      "kind": "compute", "mode": name, "file": str(path.relative_to(out))})
    videos = []
    for name in result["order"]:
        for e in result["modes"][name]["episodes"]:
            if e.get("video"):
                labels = e.get("labels") or {}
                videos.append({"mode": name, "title": result["modes"][name]["title"], "seed": e["seed"],
                               "sample_seed": e["sample_seed"], "success": e["success"], "nfe": e["nfe"],
                               "labels": labels, "file": f"videos/{e['video']}"})
    modes = {name: {k: v for k, v in m.items() if k != "episodes"} for name, m in result["modes"].items()}
    per_episode = {name: [{k: e.get(k) for k in ("seed", "sample_seed", "success", "steps", "calls", "nfe",
                                                 "policy_s", "classifier_s", "frame_s", "max_coverage")}
                          for e in m["episodes"]] for name, m in result["modes"].items()}
    return {
        "kind": "rollout", "env": result["env"], "created_at": result["created_at"],
        "code_version": result["code_version"], "policy": policy_id, "checkpoint": result["checkpoint"],
        "classifiers": [{**c, "artifact": params.classifiers[i]} for i, c in enumerate(result["classifiers"])],
        "config": result["config"], "seeds": result["seeds"], "mapping": result["mapping"],
        "max_triple": result["max_triple"], "options": result["options"], "torch_threads": result["torch_threads"],
        "device": result["device"], "vector": result["vector"], "wall_s": result["wall_s"],
        "order": result["order"], "modes": modes, "summary": result["summary"], "episodes": per_episode,
        "tables": {"time": time_table(result), "success": success_table(result), "frontier": frontier_table(result)},
        "plots": plots, "videos": videos,
        "downloads": ["result.json", "result.csv", "result.episodes.csv"],
    }


def _specs(ctx: JobContext, params: RolloutJob) -> list[Any]:
    return [_load_classifier(ctx, a, n) for a, n in zip(params.classifiers, params.classifier_names or [],
                                                        strict=True)]


def _sharded_rollout(params: RolloutJob, cfg: RolloutConfig, ctx: JobContext, out: Path) -> dict[str, Any]:
    """The run in `params.shards` child jobs (app/jobs/shards.py), pooled (policy.runtime.shards)."""
    from policy.runtime import shard_videos, sharded_rollouts

    spans = {"base": (0.0, 0.8), "derived": (0.8, 0.97)}

    def run(tasks: list[Any]) -> list[dict[str, Any]]:
        specs = []
        for i, (shard, phase, refs) in enumerate(tasks):
            video, video_episodes = shard_videos(params, shard, params.video)
            child = RolloutShard(**{**params.model_dump(), "seed": shard.seed, "episodes": shard.episodes,
                                    "inference_seeds": shard.inference_seeds, "shards": 1, "video": video,
                                    "video_episodes": video_episodes, "phase": phase, "references": refs})
            specs.append(ChildSpec(f"{phase}-{i + 1}", child.model_dump(mode="json"),
                                   shard.episodes * len(shard.inference_seeds)))
        lo, hi = spans[tasks[0][1]]
        return run_children(ctx, ROLLOUT_SHARD.name, specs,
                            report=lambda f, m: ctx.progress(lo + (hi - lo) * f, f"{tasks[0][1]} modes, {m}"))

    started = time.perf_counter()
    result = sharded_rollouts(cfg, params.shards, run)
    result["wall_s"] = time.perf_counter() - started  # this attempt's, shards in parallel
    for note in result.get("pool_notes") or []:
        ctx.log(f"pooling the shards: {note}", "warn")
    videos = ctx.checkpoint_dir / "videos"
    if videos.is_dir():
        shutil.copytree(videos, out / "videos")
    return result


def _run_rollout_shard(params: RolloutShard, ctx: JobContext) -> dict[str, Any]:
    from policy.runtime import run_rollouts

    folder = _load_policy_folder(ctx, params.policy)
    videos = parent_checkpoint(ctx) / "videos" if params.video else None  # the parent collects them
    result = run_rollouts(_settings(params, RolloutConfig), str(folder), _specs(ctx, params),
                          video_dir=str(videos) if videos else None, progress=ctx.progress,
                          should_stop=ctx.should_stop, phase=params.phase, references=params.references)
    ctx.check_stop()
    return write_output(ctx, _scrub(result, params.policy))


def _run_rollout(params: RolloutJob, ctx: JobContext) -> dict[str, Any]:
    ctx.progress(0.005, f"loading the policy checkpoint {params.policy}")  # the page shows a phase at once
    from policy.runtime import run_rollouts, write_result_files

    folder = _load_policy_folder(ctx, params.policy)
    if params.classifiers:
        ctx.progress(0.01, f"loading {len(params.classifiers)} classifier(s)")
    specs = _specs(ctx, params)
    out = ctx.work_dir / "out"
    out.mkdir(parents=True, exist_ok=True)
    cfg = _settings(params, RolloutConfig)
    if params.shards > 1:
        result = _sharded_rollout(params, cfg, ctx, out)
    else:
        # 2 % for loading, 95 % for the episodes (they report every control step), 3 % for the result files
        result = run_rollouts(cfg, str(folder), specs, video_dir=str(out / "videos") if params.video else None,
                              progress=lambda f, m: ctx.progress(0.02 + 0.95 * f, m), should_stop=ctx.should_stop)
    ctx.check_stop()
    ctx.progress(0.97, "writing the result files, plots and tables")
    _scrub(result, params.policy)
    write_result_files(result, out / "result.json")
    write_json_atomic(out / store.VIEW, _view(result, params, params.policy, out), indent=None)
    store.publish(ctx.settings, out, ctx.job_id)
    summ = result["summary"]["modes"]
    brief = {name: {k: summ[name].get(k) for k in ("title", "success_rate", "compute_s_total", "nfe_per_call",
                                                    "nfe_per_episode", "success_diff_vs_max")}
             | {"fold_compute_vs_max": (summ[name].get("fold_vs_max") or {}).get("compute_s")}
             for name in result["order"]}
    ctx.progress(1.0, f"{len(result['order'])} modes x {params.episodes} episodes done")
    return {"rollout": ctx.job_id, "page": f"/rollouts/{ctx.job_id}", "policy": params.policy,
            "classifiers": params.classifiers, "env": params.env, "modes": brief}


def _write_mapping(ctx: JobContext, art_id: str, mapping: dict[str, str], note: str) -> tuple[int, int]:
    """New mapping version in the registry's copy of the artifact + its row, in one write transaction."""
    folder = artifact_folder(ctx.db, ctx.settings, art_id)

    def tx(session: Any) -> tuple[int, int]:
        q = select(Artifact).where(Artifact.id == art_id)
        row = session.exec(q if ctx.db.is_sqlite else q.with_for_update()).one()
        before = read_manifest(folder).mapping_version  # verified: never rewrite a damaged artifact
        manifest = update_mapping(folder, mapping, note=note)
        row.mapping_version = manifest.mapping_version
        session.add(row)
        return before, manifest.mapping_version

    return ctx.db.run_write(tx, attempts=1)


def _calibration_runs(params: CalibrateJob, cfg: CalibrationConfig, ctx: JobContext,
                      at: list[float]) -> Any:
    """calibrate()'s runs_via: each validation run in `params.shards` child jobs, pooled."""
    from policy.runtime import calibration_runs
    from policy.runtime.journal import run_key

    def run(tasks: list[Any]) -> list[list[dict[str, Any]]]:
        _, mapping, need, total = tasks[0]
        run_id = hashlib.sha256(run_key(mapping, need).encode()).hexdigest()[:16]
        specs = []
        for i, (shard, mapping, need, total) in enumerate(tasks):
            child = CalibrateShard(**{**params.model_dump(), "seed": shard.seed, "episodes": shard.episodes,
                                      "inference_seeds": shard.inference_seeds, "shards": 1,
                                      "run_mapping": mapping, "need": need, "total": total, "run_id": run_id})
            specs.append(ChildSpec(f"{run_id}-{i + 1}", child.model_dump(mode="json"),
                                   shard.episodes * len(shard.inference_seeds)))
        return run_children(ctx, CALIBRATE_SHARD.name, specs,
                            report=lambda f, m: ctx.progress(at[0], f"validation run: {m}"))

    return calibration_runs(cfg, params.shards, run)


def _run_calibrate_shard(params: CalibrateShard, ctx: JobContext) -> dict[str, Any]:
    from policy.runtime import FileTally, run_calibration_shard

    folder = _load_policy_folder(ctx, params.policy)
    spec = _load_classifier(ctx, params.classifier, params.classifier_name or params.classifier)
    # the run's sibling shards count their successes here, so each stops once the verdict is certain
    tally = FileTally(parent_checkpoint(ctx) / "tallies" / params.run_id, ctx.shard_key or str(ctx.job_id))
    units = params.episodes * len(params.inference_seeds)

    def on_episode(records: list[dict[str, Any]]) -> None:
        tally.record(records)
        ctx.progress(len(records) / units, f"{len(records)}/{units} episodes")

    episodes = run_calibration_shard(_settings(params, CalibrationConfig), str(folder), spec, params.run_mapping,
                                     need=params.need, total=params.total, others=tally.others,
                                     on_episode=on_episode, should_stop=ctx.should_stop)
    ctx.check_stop()
    return write_output(ctx, episodes)


def _run_calibrate(params: CalibrateJob, ctx: JobContext) -> dict[str, Any]:
    from policy.runtime import calibrate

    folder = _load_policy_folder(ctx, params.policy)
    spec = _load_classifier(ctx, params.classifier, params.classifier_name or params.classifier)
    cfg = _settings(params, CalibrationConfig)
    at = [0.0]  # the calibration's last progress: a sharded run reports its shards there

    def tell(f: float, m: str) -> None:
        at[0] = 0.97 * f
        ctx.progress(at[0], m)

    evidence = calibrate(cfg, str(folder), spec,
                         journal=ctx.checkpoint_dir / "calibration-journal.jsonl",  # a requeued attempt resumes
                         progress=tell, should_stop=ctx.should_stop,
                         runs_via=_calibration_runs(params, cfg, ctx, at) if params.shards > 1 else None)
    ctx.check_stop()
    evidence["checkpoint"] = params.policy
    written = None
    if not params.dry_run:
        note = (f"calibrated by job {ctx.job_id} on {params.env} seeds {params.seed}.."
                f"{params.seed + params.episodes - 1}, tolerance {params.tolerance:g}, policy {params.policy}")
        before, after = _write_mapping(ctx, params.classifier, evidence["mapping"], note)
        written = {"artifact": params.classifier, "mapping_version": after, "previous_version": before}
        ctx.log(f"artifact {params.classifier}: mapping version {before} -> {after}")
    evidence["written"] = written
    out = ctx.work_dir / "out"
    write_json_atomic(out / "calibration.json", evidence)
    write_json_atomic(out / store.VIEW, {"kind": "calibrate", "env": params.env, "policy": params.policy,
                                        "artifact": params.classifier, "evidence": evidence,
                                        "downloads": ["calibration.json"], "plots": [], "videos": []}, indent=None)
    store.publish(ctx.settings, out, ctx.job_id)
    ctx.progress(1.0, f"mapping {json.dumps(evidence['mapping'])}"
                 + (f" written as version {written['mapping_version']}" if written else " (dry run: not written)"))
    return {"calibration": ctx.job_id, "page": f"/rollouts/{ctx.job_id}", "mapping": evidence["mapping"],
            "base_mapping": evidence["base_mapping"], "baseline": {k: evidence["baseline"].get(k) for k in
                                                                   ("success_rate", "n_success", "episodes")},
            "written": written}


# ------------------------------------------------------------------------------------------- registration


ROLLOUT = JobKind(
    name="rollout", title="Rollouts: compare modes",
    description="Runs the policy in every mode (max, min, adaptive per classifier, oracle, random, matched, "
                "fixed:T, the frontier) on the same seeds; the result page has the paper's tables, plots and "
                "videos.",
    config=RolloutJob, prepare=_prepare_rollout, runner=_run_rollout,
)
def _shard_only(params: Any, ctx: SubmitContext) -> Prepared:
    raise Invalid("params: a shard job is created by its parent (give the rollout or calibrate job shards > 1)")


ROLLOUT_SHARD = JobKind(
    name="rollout-shard", title="Rollouts: one shard",
    description="A part of a sharded rollout job (its env seeds x inference seeds), started by that job.",
    config=RolloutShard, prepare=_shard_only, runner=_run_rollout_shard, form=False,
)
CALIBRATE_SHARD = JobKind(
    name="calibrate-shard", title="Mapping calibration: one shard",
    description="A part of one validation run of a sharded calibrate job, started by that job.",
    config=CalibrateShard, prepare=_shard_only, runner=_run_calibrate_shard, form=False,
)
CALIBRATE = JobKind(
    name="calibrate", title="Mapping calibration",
    description="Per label, the cheapest triple whose success (other labels at max) stays within the tolerance "
                "of all-max on validation seeds; written as a new mapping version of the artifact.",
    config=CalibrateJob, prepare=_prepare_calibrate, runner=_run_calibrate,
)
