"""The ``rollout`` and ``calibrate`` job kinds: policy.runtime.run_rollouts / calibrate on a worker.

Both name the policy checkpoint by its registry id (app.jobs.policies) and classifier artifacts by their
artifact ids; submission checks that they exist, that their labels are covered by a given mapping, the modes,
seeds and triples, so a bad request is a 422 naming ``params.<name>`` before anything runs (no torch is
imported in the web process for that). The runner loads the verified folders and reports progress after every
episode; ``should_stop`` is checked before every control step, so a cancel stops within one step.

Outputs (app.jobs.rollouts): ``rollouts/<job id>/`` with the result JSON/CSV, the plots, the videos and the
page's ``view.json``, renamed there as the runner's last step. Stored results name the checkpoint and the
classifiers by id, never by server path.

A calibrate job writes the chosen mapping as a new mapping version into the registry's copy of the artifact
(``artifacts/<id>/manifest.json`` through classifiers.artifact.update_mapping: only the manifest changes, so the
sha256 of every other file it lists still holds) and updates the registry row's ``mapping_version`` in the same
database transaction, which also serialises two calibrations of one artifact.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from sqlmodel import select

from app.core.files import write_json_atomic
from app.jobs import rollouts as store
from app.jobs.context import JobContext
from app.jobs.registry import JobKind, Param, Prepared, SubmitContext, parse_mapping_param, register_kind
from app.models import Artifact
from app.services.errors import Invalid, NotFound
from policy.vocab import DEVICES, ROLLOUT_MODES, SMOOTHING, TASKS

MODE_KINDS = ROLLOUT_MODES
ENVS = TASKS


# ------------------------------------------------------------------------------------------- submit side


def _policy(params: dict[str, Any], ctx: SubmitContext) -> dict[str, Any]:
    from app.jobs.policies import get_policy

    try:
        return get_policy(ctx.db, ctx.settings, params["policy"])
    except NotFound:
        raise Invalid(f"params.policy: no policy checkpoint {params['policy']!r} (see GET /api/policies)") from None


def _artifact(ctx: SubmitContext, art_id: str, where: str) -> tuple[Artifact, Any]:
    from app.jobs.artifacts import ARTIFACT_ID_RE, artifact_folder
    from classifiers.artifact import ArtifactError, read_manifest

    if not ARTIFACT_ID_RE.match(art_id):
        raise Invalid(f"{where}: {art_id!r} is not an artifact id (art-...)")
    with ctx.db.read() as session:
        row = session.get(Artifact, art_id)
    if row is None:
        raise Invalid(f"{where}: no artifact {art_id!r}")
    try:
        manifest = read_manifest(artifact_folder(ctx.db, ctx.settings, art_id), verify=False)
    except (ArtifactError, NotFound) as exc:
        raise Invalid(f"{where}: artifact {art_id} cannot be read ({exc})") from None
    return row, manifest


def _same_task(manifest: Any, art_id: str, env: str, where: str) -> None:
    """Refused at submit, not after the job has loaded the policy (the runtime checks the same)."""
    if manifest.env and manifest.env != env:
        raise Invalid(f"{where}: artifact {art_id} learned from {manifest.env!r} frames, this run is on {env!r}: "
                      f"choose a classifier trained on {env} frames")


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


def _mapping(value: Any, classes: list[list[str]], where: str = "params.mapping") -> dict[str, str] | None:
    from policy.triple import format_mapping

    if value is None:
        return None
    parsed, _preset = parse_mapping_param(value, where)
    for cls in classes:
        missing = [c for c in cls if c not in parsed]
        if missing:
            raise Invalid(f"{where}: no triple for labels {missing} of a chosen classifier")
    return format_mapping(parsed)


def _triple(value: str | None, where: str) -> str | None:
    from policy.triple import Triple, TripleError

    if value is None:
        return None
    try:
        return str(Triple.parse(value))
    except TripleError as exc:
        raise Invalid(f"{where}: {exc}") from None


def _modes(text: str, n_classifiers: int) -> str:
    items = [m.strip() for m in text.split(",") if m.strip()]
    if not items:
        raise Invalid(f"params.modes: give at least one of {', '.join(MODE_KINDS)}")
    for item in items:
        kind, _, rest = item.partition(":")
        if kind.lower() not in MODE_KINDS:
            raise Invalid(f"params.modes: unknown mode {item!r} (choose from {', '.join(MODE_KINDS)}, fixed:TRIPLE)")
        if kind.lower() == "fixed":
            _triple(rest, f"params.modes: {item!r}")
        elif rest:
            raise Invalid(f"params.modes: {item!r}: only fixed takes an argument")
        if kind.lower() == "adaptive" and not n_classifiers:
            raise Invalid("params.modes: adaptive needs at least one classifier (params.classifiers)")
    return ",".join(items)


def _check_sample_seeds(seeds: list[int]) -> None:
    if not seeds or len(set(seeds)) != len(seeds):
        raise Invalid("params.sample_seeds: give one or more different inference seeds")


def _env(params: dict[str, Any], pol: dict[str, Any]) -> str:
    task = (pol.get("config") or {}).get("task")
    env = params.get("env") or task
    if env not in ENVS:
        raise Invalid(f"params.env: choose one of {', '.join(ENVS)} (the checkpoint says {task!r})")
    if task and task != "unknown" and env != task:
        raise Invalid(f"params.env: the checkpoint {pol['id']} was trained on {task!r}, not {env!r}")
    return env


def _check_action_steps(params: dict[str, Any], pol: dict[str, Any]) -> None:
    """The execution horizon must fit the checkpoint's chunk (checked here, so the job does not fail later)."""
    n, cfg = params.get("action_steps"), pol.get("config") or {}
    if n is None or not {"horizon", "n_obs_steps"} <= set(cfg):
        return
    from policy.configuration_sip import max_action_steps  # plain data, no torch in the web process

    most = max_action_steps(int(cfg["horizon"]), int(cfg["n_obs_steps"]))
    if n > most:
        raise Invalid(f"params.action_steps: the checkpoint {pol['id']} predicts {cfg['horizon']} actions from "
                      f"{cfg['n_obs_steps']} observed steps, so at most {most} can be executed per call, not {n}")


def _check_escalate(out: dict[str, Any], classes: list[list[str]]) -> None:
    from policy.runtime import RuntimeConfigError
    from policy.runtime.controller import check_escalate, parse_escalate

    try:
        escalate = parse_escalate(out.get("escalate"))
        for i, labels in enumerate(classes):
            check_escalate(escalate, labels, f"the classes of classifier {i}")
    except RuntimeConfigError as exc:
        raise Invalid(f"params.{exc}") from None
    out["escalate"] = escalate or None
    out["escalate_triple"] = _triple(out.get("escalate_triple"), "params.escalate_triple")


def _prepare_rollout(params: dict[str, Any], ctx: SubmitContext) -> Prepared:
    out = dict(params)
    pol = _policy(out, ctx)
    out["env"] = _env(out, pol)
    _check_action_steps(out, pol)
    ids = list(out.get("classifiers") or [])
    if len(set(ids)) != len(ids):
        raise Invalid("params.classifiers: an artifact is named twice")
    found = [_artifact(ctx, a, f"params.classifiers[{i}]") for i, a in enumerate(ids)]
    for i, (a, (_, manifest)) in enumerate(zip(ids, found, strict=True)):
        _same_task(manifest, a, out["env"], f"params.classifiers[{i}]")
    out["classifier_names"] = _names([row for row, _ in found])
    out["mapping"] = _mapping(out.get("mapping"), [list(m.classes) for _, m in found])
    out["max_triple"] = _triple(out.get("max_triple"), "params.max_triple")
    out["modes"] = _modes(out["modes"], len(ids))
    _check_sample_seeds(out["sample_seeds"])
    if out.get("hold_up") is not None and out["hold_up"] < 1:
        raise Invalid("params.hold_up: must be at least 1")
    _check_escalate(out, [list(m.classes) for _, m in found])
    notes = [f"policy {pol['id']} ({pol.get('name')}), {out['env']}, classifiers "
             f"{', '.join(f'{n}={a}' for n, a in zip(out['classifier_names'], ids, strict=True)) or 'none'}"]
    return Prepared(out, "cpu", notes=notes)


def _prepare_calibrate(params: dict[str, Any], ctx: SubmitContext) -> Prepared:
    out = dict(params)
    pol = _policy(out, ctx)
    out["env"] = _env(out, pol)
    _check_action_steps(out, pol)
    row, manifest = _artifact(ctx, out["classifier"], "params.classifier")
    _same_task(manifest, row.id, out["env"], "params.classifier")
    out["classifier_name"] = _names([row])[0]
    out["mapping"] = _mapping(out.get("mapping"), [list(manifest.classes)])
    out["max_triple"] = _triple(out.get("max_triple"), "params.max_triple")
    _check_escalate(out, [list(manifest.classes)])
    if out.get("grid") is not None:
        if not out["grid"]:
            raise Invalid("params.grid: give at least one candidate triple (or leave it out: the ablation grid)")
        out["grid"] = [_triple(t, f"params.grid[{i}]") for i, t in enumerate(out["grid"])]
    val = range(out["seed"], out["seed"] + out["episodes"])
    test = range(out["test_seed"], out["test_seed"] + out["test_episodes"])
    if len(test) and val.start < test.stop and test.start < val.stop:
        raise Invalid(f"params.seed: validation seeds {val.start}..{val.stop - 1} overlap the test seeds "
                      f"{test.start}..{test.stop - 1}; calibrate on other seeds")
    _check_sample_seeds(out["sample_seeds"])
    if out["min_share"] > 0 and not out["verify"]:
        raise Invalid("params.min_share: skipping a rare label's search needs verify (the whole-mapping check "
                      "decides its triple)")
    notes = [f"calibrating artifact {row.id} (mapping version {row.mapping_version}) with policy {pol['id']} on "
             f"{out['env']} validation seeds {val.start}..{val.stop - 1}"]
    return Prepared(out, "cpu", project_id=row.project_id, notes=notes)


# ------------------------------------------------------------------------------------------- worker side


def _load_policy_folder(ctx: JobContext, policy_id: str) -> Path:
    from app.jobs.policies import policy_folder

    return policy_folder(ctx.db, ctx.settings, policy_id, verify=True)


def _load_classifier(ctx: JobContext, art_id: str, name: str) -> Any:
    from app.jobs.artifacts import artifact_folder
    from classifiers.artifact import load_artifact, read_manifest
    from policy.runtime import ClassifierSpec

    folder = artifact_folder(ctx.db, ctx.settings, art_id)
    manifest = read_manifest(folder)  # every file's sha256: a damaged artifact is an error naming it
    ctx.log(f"classifier {name}: artifact {art_id} ({manifest.kind}, mapping version {manifest.mapping_version})")
    return ClassifierSpec(name, load_artifact(folder), dict(manifest.mapping), source=art_id, kind=manifest.kind,
                          env=manifest.env,
                          info={"artifact": art_id, "mapping_version": manifest.mapping_version,
                                "snapshot": manifest.snapshot})


def _threads(params: dict[str, Any]) -> int | None:
    return int(params["threads"]) if params.get("threads") else None


def _scrub(result: dict[str, Any], policy_id: str) -> dict[str, Any]:
    """The stored result names the checkpoint by id and keeps no server paths."""
    result["checkpoint"]["path"] = None
    result["checkpoint"]["policy"] = policy_id
    result["config"]["ckpt"] = policy_id
    result["config"]["video_dir"] = None
    result["video_dir"] = None
    return result


def _view(result: dict[str, Any], params: dict[str, Any], policy_id: str, out: Path) -> dict[str, Any]:
    from policy.runtime import plot_compute_along_episode, plot_success_vs_compute, success_table, time_table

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
        "classifiers": [{**c, "artifact": params["classifiers"][i]} for i, c in enumerate(result["classifiers"])],
        "config": result["config"], "seeds": result["seeds"], "mapping": result["mapping"],
        "max_triple": result["max_triple"], "options": result["options"], "torch_threads": result["torch_threads"],
        "device": result["device"], "vector": result["vector"], "wall_s": result["wall_s"],
        "order": result["order"], "modes": modes, "summary": result["summary"], "episodes": per_episode,
        "tables": {"time": time_table(result), "success": success_table(result)},
        "plots": plots, "videos": videos,
        "downloads": ["result.json", "result.csv", "result.episodes.csv"],
    }


def _run_rollout(params: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
    from app.cli.commands_rollout import write_result_files
    from policy.runtime import RolloutConfig, run_rollouts

    folder = _load_policy_folder(ctx, params["policy"])
    specs = [_load_classifier(ctx, a, n) for a, n in zip(params["classifiers"], params["classifier_names"],
                                                         strict=True)]
    out = ctx.work_dir / "out"
    out.mkdir(parents=True, exist_ok=True)
    cfg = RolloutConfig(
        env=params["env"], ckpt=str(folder), classifiers=specs, modes=params["modes"], episodes=params["episodes"],
        seed=params["seed"], sample_seeds=list(params["sample_seeds"]), vector=params["vector"],
        mapping=params.get("mapping"), max_triple=params.get("max_triple"),
        confidence_threshold=params.get("confidence_threshold"), smoothing=params["smoothing"], hold=params["hold"],
        hold_up=params.get("hold_up"), escalate=params.get("escalate"), escalate_triple=params.get("escalate_triple"),
        frame_size=params["frame_size"], batched=params["batched"],
        max_steps=params.get("max_steps"), action_steps=params.get("action_steps"),
        video_dir=str(out / "videos") if params["video"] else None, video_size=params["video_size"],
        video_episodes=params.get("video_episodes"), threads=_threads(params), device=params["device"])
    result = run_rollouts(cfg, progress=lambda f, m: ctx.progress(0.97 * f, m), should_stop=ctx.should_stop)
    ctx.check_stop()
    ctx.progress(0.97, "writing the result files, plots and tables")
    _scrub(result, params["policy"])
    write_result_files(result, out / "result.json")
    write_json_atomic(out / store.VIEW, _view(result, params, params["policy"], out), indent=None)
    store.publish(ctx.settings, out, ctx.job_id)
    summ = result["summary"]["modes"]
    brief = {name: {k: summ[name].get(k) for k in ("title", "success_rate", "compute_s_total", "nfe_per_call",
                                                    "nfe_per_episode", "success_diff_vs_max")}
             | {"fold_compute_vs_max": (summ[name].get("fold_vs_max") or {}).get("compute_s")}
             for name in result["order"]}
    ctx.progress(1.0, f"{len(result['order'])} modes x {params['episodes']} episodes done")
    return {"rollout": ctx.job_id, "page": f"/rollouts/{ctx.job_id}", "policy": params["policy"],
            "classifiers": params["classifiers"], "env": params["env"], "modes": brief}


def _write_mapping(ctx: JobContext, art_id: str, mapping: dict[str, str], note: str) -> tuple[int, int]:
    """New mapping version in the registry's copy of the artifact + its row, in one write transaction."""
    from app.jobs.artifacts import artifact_folder
    from classifiers.artifact import read_manifest, update_mapping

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


def _run_calibrate(params: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
    from policy.runtime import CalibrationConfig, calibrate

    folder = _load_policy_folder(ctx, params["policy"])
    spec = _load_classifier(ctx, params["classifier"], params["classifier_name"])
    cfg = CalibrationConfig(
        env=params["env"], ckpt=str(folder), classifier=spec, mapping=params.get("mapping"),
        max_triple=params.get("max_triple"), grid=params.get("grid"), seed=params["seed"],
        episodes=params["episodes"], sample_seeds=list(params["sample_seeds"]), tolerance=params["tolerance"],
        min_share=params["min_share"], margin_se=params["margin_se"], backoff_slack=params["backoff_slack"],
        test_seed=params["test_seed"],
        test_episodes=params["test_episodes"],
        verify=params["verify"],
        vector=params["vector"], confidence_threshold=params.get("confidence_threshold"),
        smoothing=params["smoothing"], hold=params["hold"], escalate=params.get("escalate"),
        escalate_triple=params.get("escalate_triple"), frame_size=params["frame_size"],
        max_steps=params.get("max_steps"), action_steps=params.get("action_steps"), threads=_threads(params),
        device=params["device"],
        journal=ctx.checkpoint_dir / "calibration-journal.jsonl")  # a requeued attempt resumes from it
    evidence = calibrate(cfg, progress=lambda f, m: ctx.progress(0.97 * f, m), should_stop=ctx.should_stop)
    ctx.check_stop()
    evidence["checkpoint"] = params["policy"]
    written = None
    if not params["dry_run"]:
        note = (f"calibrated by job {ctx.job_id} on {params['env']} seeds {params['seed']}.."
                f"{params['seed'] + params['episodes'] - 1}, tolerance {params['tolerance']:g}, policy "
                f"{params['policy']}")
        before, after = _write_mapping(ctx, params["classifier"], evidence["mapping"], note)
        written = {"artifact": params["classifier"], "mapping_version": after, "previous_version": before}
        ctx.log(f"artifact {params['classifier']}: mapping version {before} -> {after}")
    evidence["written"] = written
    out = ctx.work_dir / "out"
    write_json_atomic(out / "calibration.json", evidence)
    write_json_atomic(out / store.VIEW, {"kind": "calibrate", "env": params["env"], "policy": params["policy"],
                                        "artifact": params["classifier"], "evidence": evidence,
                                        "downloads": ["calibration.json"], "plots": [], "videos": []}, indent=None)
    store.publish(ctx.settings, out, ctx.job_id)
    ctx.progress(1.0, f"mapping {json.dumps(evidence['mapping'])}"
                 + (f" written as version {written['mapping_version']}" if written else " (dry run: not written)"))
    return {"calibration": ctx.job_id, "page": f"/rollouts/{ctx.job_id}", "mapping": evidence["mapping"],
            "base_mapping": evidence["base_mapping"], "baseline": {k: evidence["baseline"].get(k) for k in
                                                                   ("success_rate", "n_success", "episodes")},
            "written": written}


# ------------------------------------------------------------------------------------------- registration


def _shared() -> tuple[Param, ...]:
    return (
        Param("policy", "str", required=True, help="policy checkpoint id (pol-... or repo-...; GET /api/policies)"),
        Param("env", "choice", default=None, choices=ENVS, help="default: the checkpoint's task"),
        Param("sample_seeds", "int-list", default=[0], minimum=0, maximum=2**31 - 1,
              help="inference seeds (the spread is across them)"),
        Param("vector", "int", default=8, minimum=1, maximum=256, help="environments run side by side"),
        Param("mapping", "mapping", default=None, nullable=True,
              help="override the artifact's mapping: a preset (paper, paper-3level) or label -> triple"),
        Param("max_triple", "str", help="triple of the max mode (default: the mapping's costliest)"),
        Param("confidence_threshold", "float", default=None, nullable=True, minimum=0.0, maximum=1.0,
              help="below it the costlier triple of the top two labels is used"),
        Param("smoothing", "choice", default="none", choices=SMOOTHING),
        Param("hold", "int", default=2, minimum=1, maximum=1000, help="hysteresis: steps a new label must persist"),
        Param("escalate", "str", default=None, nullable=True,
              help="adaptive: LABEL:N[,...]; a label kept more than N control steps in a row gets escalate_triple"),
        Param("escalate_triple", "str", default=None, nullable=True,
              help="triple of an escalated step (default: the max triple)"),
        Param("frame_size", "int", default=96, minimum=8, maximum=1024),
        Param("max_steps", "int", default=None, nullable=True, minimum=1, maximum=100000,
              help="override the task's step limit"),
        Param("action_steps", "int", default=None, nullable=True, minimum=1, maximum=64,
              help="actions executed per policy call (default: the checkpoint's n_action_steps)"),
        Param("device", "choice", default="cpu", choices=DEVICES),
        Param("threads", "int", default=None, nullable=True, minimum=1, maximum=256, help="torch threads"),
    )


register_kind(JobKind(
    name="rollout", title="Rollouts: compare modes",
    description="Runs the policy in every mode (max, min, adaptive per classifier, oracle, random, matched, "
                "fixed:T) on the same seeds; the result page has the paper's tables, plots and videos.",
    params=(
        *_shared(),
        Param("classifiers", "str-list", default=[], help="classifier artifact ids (art-...), one adaptive mode each"),
        Param("modes", "str", default="max,min,adaptive,oracle,random,matched",
              help="comma-separated: max, min, adaptive, oracle, random, matched, fixed:TRIPLE"),
        Param("episodes", "int", default=50, minimum=1, maximum=10000),
        Param("seed", "int", default=100000, minimum=0, maximum=2**31 - 1,
              help="env seed of the first episode (Push-T test states from 100000)"),
        Param("hold_up", "int", default=None, nullable=True, minimum=1, maximum=1000,
              help="hysteresis for a costlier label (default: hold)"),
        Param("batched", "bool", default=True, help="group environments by triple (one sampler call per group)"),
        Param("video", "bool", default=False, help="episode videos with label and triple drawn"),
        Param("video_episodes", "int", default=2, nullable=True, minimum=0, maximum=10000,
              help="videos per mode (first inference seed); empty: all"),
        Param("video_size", "int", default=256, minimum=16, maximum=1024),
    ),
    prepare=_prepare_rollout, runner=_run_rollout,
))
register_kind(JobKind(
    name="calibrate", title="Mapping calibration",
    description="Per label, the cheapest triple whose success (other labels at max) stays within the tolerance "
                "of all-max on validation seeds; written as a new mapping version of the artifact.",
    params=(
        *_shared(),
        Param("classifier", "str", required=True, help="the artifact id whose mapping is calibrated"),
        Param("seed", "int", default=300000, minimum=0, maximum=2**31 - 1, help="first validation seed"),
        Param("episodes", "int", default=50, minimum=1, maximum=10000, help="validation episodes"),
        Param("test_seed", "int", default=100000, minimum=0, maximum=2**31 - 1,
              help="first test seed (validation seeds must avoid the test seeds)"),
        Param("test_episodes", "int", default=50, minimum=0, maximum=10000),
        Param("tolerance", "float", default=0.02, minimum=0.0, maximum=0.99,
              help="allowed success loss against all-max (0.02 = 2 points)"),
        Param("min_share", "float", default=0.0, minimum=0.0, maximum=0.99,
              help="labels below this share of the all-max calls skip their search (cheapest candidate; the "
                   "whole-mapping check decides)"),
        Param("margin_se", "float", default=0.0, minimum=0.0, maximum=5.0,
              help="the floor rises by this many standard errors of a success-rate difference (1: a "
                   "candidate must be within the tolerance with some confidence, not by luck of the seeds)"),
        Param("backoff_slack", "int", default=1, minimum=0, maximum=1000,
              help="episodes a costlier back-off step must win back beyond the cheaper steps' best (a "
                   "one-episode lead between whole mappings on the same seeds is noise)"),
        Param("grid", "str-list", default=None, nullable=True,
              help="candidate triples (default: the 72-triple ablation grid)"),
        Param("verify", "bool", default=True, help="finally run the whole new mapping once"),
        Param("dry_run", "bool", default=False, help="do not write the mapping into the artifact"),
    ),
    prepare=_prepare_calibrate, runner=_run_calibrate,
))
