"""What the Rollouts page starts from, and what a rollout will cost before it is started.

- ``defaults(db, settings, policy_id)``: a run that finishes in about a minute on this kind of machine (the
  Push-T v2 checkpoint, 10 episodes, the cheap modes beside max), the newest classifier of the checkpoint's task
  that beats its majority baseline (one that does not is listed as flagged and never pre-selected), and the
  calibrated mapping when there is one for that checkpoint and classifier.
- ``estimate(db, settings, run)``: seconds for a planned rollout, mode by mode: runs x calls per episode x
  (NFE per call x policy ms per NFE + classifier ms per call + actions per call x simulator ms per step), plus
  the videos and the job's start-up. Every cost comes from the newest succeeded rollouts of this data dir that
  measured it (the results record the policy, classifier and simulator time of every call), else from a stated
  default; the answer names the source of each.

A calibrated mapping is either the artifact's own current mapping version when a calibrate job of this data dir
wrote it for this checkpoint, or an entry of the repository's ``checkpoints/calibrations.json`` whose policy and
artifact weights (sha256) are the chosen checkpoint's and artifact's.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

from sqlmodel import col, select

from app.core.config import Settings
from app.core.db import Database
from app.models import Artifact, Job, JobStatus
from app.services.artifacts import artifact_folder, list_artifacts
from app.services.errors import NotFound
from app.services.policies import REPO_CHECKPOINTS, list_policies, policy_folder
from app.services.rollouts import VIEW, rollouts_dir
from classifiers.artifact import ArtifactError, read_manifest, sha256_file

DEFAULT_POLICY = "repo-pusht_lowdim_v2"
DEFAULT_EPISODES = 10
# max is the reference, min the floor, matched the uniform budget at adaptive's NFE (does the classifier help?);
# oracle, random and frontier are one tick away (the estimate says what each adds).
DEFAULT_MODES = "max,min,adaptive,matched"
CALIBRATIONS_FILE = "calibrations.json"
HISTORY_RUNS = 30  # newest succeeded rollouts read for measured costs
TASK_MAX_STEPS = {"pusht": 300, "lift": 400}  # the tasks' own step limits (policy/envs): the calls' upper bound


@dataclass(frozen=True)
class Cost:
    """One number of the estimate and where it came from."""

    value: float
    source: str

    def as_dict(self) -> dict[str, Any]:
        return {"value": round(self.value, 4), "source": self.source}


# Stated defaults, used when no earlier rollout of this data dir measured the number (docs/ui.md "Rollouts" says
# where each comes from): the committed Push-T checkpoint with 10 envs side by side, 1 torch thread, on a quiet
# 2-core machine. The first run of a checkpoint replaces them with what it measured.
DEFAULT_COSTS: dict[str, dict[str, Cost]] = {
    "pusht": {
        "policy_ms_per_nfe": Cost(2.0, "default: repo-pusht_lowdim_v2, 10 envs side by side, 1 thread, quiet machine"),
        "calls_per_episode": Cost(24.0, "default: repo-pusht_lowdim_v2 on seeds 100000..100009, 8 actions a call"),
        "sim_ms_per_step": Cost(1.0, "default: gym-pusht, state observation"),
        "frame_ms": Cost(1.0, "default: a 96 px Push-T frame for the classifier"),
        "video_ms_per_step": Cost(4.0, "default: a 256 px Push-T frame with its caption, and its encoding"),
    },
    "lift": {
        "policy_ms_per_nfe": Cost(2.0, "default: the Push-T figure (no Lift run measured here yet)"),
        "calls_per_episode": Cost(7.0, "default: repo-lift_lowdim, about 47 steps an episode, 8 actions a call"),
        "sim_ms_per_step": Cost(5.0, "default: robosuite Lift, low-dim observation"),
        "frame_ms": Cost(35.0, "default: an 84 px robosuite camera frame for the classifier"),
        "video_ms_per_step": Cost(40.0, "default: a 256 px robosuite camera frame, and its encoding"),
    },
    "can": {
        "policy_ms_per_nfe": Cost(2.0, "default: the Push-T figure (no Can run measured here yet)"),
        "calls_per_episode": Cost(16.0, "default: repo-can_lowdim, about 125 steps an episode, 8 actions a call"),
        "sim_ms_per_step": Cost(20.0, "default: robosuite PickPlaceCan, low-dim observation, at load 3-5"),
        "frame_ms": Cost(35.0, "default: the Lift figure for an 84 px robosuite camera frame"),
        "video_ms_per_step": Cost(40.0, "default: the Lift figure for a 256 px robosuite frame, and its encoding"),
    },
}
DEFAULT_OVERHEAD = Cost(10.0, "default: loading the checkpoint and classifiers, making the envs, writing plots")
DEFAULT_CLASSIFIER_MS = 2.0  # per call, when neither an earlier run nor the manifest's latency has a figure


# ------------------------------------------------------------------------------------------- calibrations


@lru_cache(maxsize=64)
def _sha(path: str, size: int, mtime_ns: int) -> str:
    return sha256_file(Path(path))


def _weights_sha(folder: Path, name: str = "model.safetensors") -> str | None:
    path = folder / name
    try:
        st = path.stat()
    except OSError:
        return None
    return _sha(str(path), st.st_size, st.st_mtime_ns)


def committed_calibrations(repo_dir: Path | None = None) -> list[dict[str, Any]]:
    """The entries of checkpoints/calibrations.json ([] when the file is missing or not ours)."""
    path = (repo_dir or REPO_CHECKPOINTS) / CALIBRATIONS_FILE
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return []
    if not isinstance(data, dict) or data.get("format") != "dasip-calibrations":
        return []
    return [e for e in data.get("calibrations") or [] if isinstance(e, dict) and isinstance(e.get("mapping"), dict)]


def _job_calibration(db: Database, settings: Settings, row: Artifact, policy_id: str) -> dict[str, Any] | None:
    """The calibrate job that wrote the artifact's current mapping version, when it calibrated this policy."""
    if row.mapping_version <= 1:
        return None
    with db.read() as session:
        jobs = session.exec(select(Job).where(Job.kind == "calibrate", Job.status == JobStatus.succeeded.value)
                            .order_by(col(Job.id).desc()).limit(500)).all()
    for job in jobs:
        written = (job.result or {}).get("written") or {}
        if written.get("artifact") != row.id or written.get("mapping_version") != row.mapping_version:
            continue
        params = job.params or {}
        if params.get("policy") != policy_id:
            return None  # the artifact's mapping was calibrated for another checkpoint
        first, n = int(params.get("seed", 0)), int(params.get("episodes", 0))
        max_triple = None
        try:
            evidence = json.loads((rollouts_dir(settings) / str(job.id) / "calibration.json").read_text())
            max_triple = evidence.get("max_triple")
        except (OSError, json.JSONDecodeError, AttributeError):
            pass
        return {"source": "job", "job": job.id, "artifact": row.id, "mapping": None, "max_triple": max_triple,
                "mapping_version": row.mapping_version,
                "text": f"the artifact's mapping version {row.mapping_version}, calibrated by job {job.id} for "
                        f"this checkpoint on validation seeds {first}..{first + n - 1}"}
    return None


def calibration_for(db: Database, settings: Settings, policy_id: str, artifact_id: str, *,
                    repo_dir: Path | None = None) -> dict[str, Any] | None:
    """The calibrated mapping for this checkpoint and artifact, or None. ``mapping`` is None when it is the
    artifact's own (nothing to override), else the label -> triple object a rollout passes as ``mapping``."""
    with db.read() as session:
        row = session.get(Artifact, artifact_id)
    if row is None:
        return None
    found = _job_calibration(db, settings, row, policy_id)
    if found is not None:
        return found
    try:
        manifest = read_manifest(artifact_folder(db, settings, artifact_id), verify=False)
        pol_folder = policy_folder(db, settings, policy_id, verify=False, repo_dir=repo_dir)
    except (ArtifactError, NotFound):
        return None
    art_sha = manifest.files.get("model.safetensors")
    for entry in committed_calibrations(repo_dir):
        if art_sha is None or entry.get("artifact_sha256") != art_sha:
            continue
        if entry.get("policy_sha256") != _weights_sha(pol_folder):
            continue
        if any(c not in entry["mapping"] for c in manifest.classes):
            continue
        return {"source": "committed", "job": None, "artifact": artifact_id, "mapping": dict(entry["mapping"]),
                "max_triple": entry.get("max_triple"),
                "text": f"calibrated for {entry.get('policy')} with {entry.get('artifact')} on "
                        f"{entry.get('validation')} ({entry.get('source')})"}
    return None


# ------------------------------------------------------------------------------------------- defaults


def _choose_policy(policies: list[dict[str, Any]], policy_id: str | None) -> dict[str, Any] | None:
    if policy_id:
        for p in policies:
            if p["id"] == policy_id:
                return p
        raise NotFound(f"no policy checkpoint {policy_id!r} (see GET /api/policies)")
    by_id = {p["id"]: p for p in policies}
    if DEFAULT_POLICY in by_id:
        return by_id[DEFAULT_POLICY]
    pusht = [p for p in policies if (p.get("config") or {}).get("task") == "pusht"]
    return (pusht or policies or [None])[0]


def defaults(db: Database, settings: Settings, policy_id: str | None = None, *,
             repo_dir: Path | None = None) -> dict[str, Any]:
    """The Rollouts form's starting values for a checkpoint (default: the Push-T v2 one)."""
    policies = list_policies(db, settings, repo_dir=repo_dir)
    pol = _choose_policy(policies, policy_id)
    out: dict[str, Any] = {"policy": None, "task": None, "episodes": DEFAULT_EPISODES, "vector": DEFAULT_EPISODES,
                           "modes": DEFAULT_MODES, "video_episodes": 0, "classifiers": [], "mapping": None,
                           "max_triple": None, "calibration": None, "flagged": [], "notes": []}
    if pol is None:
        out["notes"].append("no policy checkpoint yet: train one here or `dasip policy import PATH`")
        return out
    task = (pol.get("config") or {}).get("task") or ""
    out.update(policy=pol["id"], task=task or None)
    fitting = [a for a in list_artifacts(db) if not a.get("env") or not task or a["env"] == task]
    for a in fitting:
        if a["beats_baseline"] is False:
            m = a.get("metrics") or {}
            out["flagged"].append({"id": a["id"], "name": a["name"], "accuracy": m.get("accuracy"),
                                   "baseline_accuracy": m.get("baseline_accuracy"),
                                   "baseline_label": m.get("baseline_label")})
    good = [a for a in fitting if a["beats_baseline"]]  # newest first; unknown accuracy is not "beats"
    if not good:
        out["notes"].append(f"no classifier of {task or 'this task'} beats its majority baseline: the adaptive "
                            "mode needs one (train one on the Jobs page)")
        return out
    chosen = good[0]
    out["classifiers"] = [chosen["id"]]
    cal = calibration_for(db, settings, pol["id"], chosen["id"], repo_dir=repo_dir)
    if cal is not None:
        # max stays the mapping's costliest triple (a minute's run); the calibration's own max is named beside it
        out.update(calibration=cal, mapping=cal["mapping"])
    else:
        out["notes"].append(f"no calibrated mapping for {chosen['name']} with this checkpoint: the artifact's "
                            "own mapping is used (a calibration job makes one)")
    return out


# ------------------------------------------------------------------------------------------- estimate


@dataclass(frozen=True)
class PlannedMode:
    """One mode of a planned run as plain data: a fixed NFE per call, or label -> NFE when labels pick it."""

    name: str
    kind: str
    title: str
    nfe: int | None = None
    mapping: dict[str, int] | None = None
    mapping_key: str | None = None  # the label -> triple mapping as text (to find runs that used it)
    artifact: str | None = None  # adaptive: its artifact; random/matched: the reference's


@dataclass(frozen=True)
class PlannedRun:
    policy: str
    task: str
    modes: list[PlannedMode]
    episodes: int
    inference_seeds: int
    action_steps: int
    max_steps: int | None = None
    videos: int = 0  # video episodes per mode (first inference seed)
    artifacts: dict[str, dict[str, Any]] = field(default_factory=dict)  # id -> manifest metrics


@dataclass
class _History:
    """Costs measured by earlier rollouts (each keeps the newest run that measured it)."""

    policy_ms_per_nfe: Cost | None = None
    calls_per_episode: Cost | None = None
    sim_ms_per_step: Cost | None = None
    overhead: Cost | None = None
    classifier_ms: dict[str, Cost] = field(default_factory=dict)  # artifact id -> ms per call (with its frame)
    label_nfe: dict[tuple[str, str, str], Cost] = field(default_factory=dict)  # (kind, artifact, mapping)


def _views(db: Database, settings: Settings) -> list[tuple[Job, dict[str, Any]]]:
    with db.read() as session:
        jobs = session.exec(select(Job).where(Job.kind == "rollout", Job.status == JobStatus.succeeded.value)
                            .order_by(col(Job.id).desc()).limit(HISTORY_RUNS)).all()
    out = []
    for job in jobs:
        path = rollouts_dir(settings) / str(job.id) / VIEW
        try:
            view = _read_view(str(path), path.stat().st_mtime_ns)
        except (OSError, json.JSONDecodeError):
            continue
        if isinstance(view, dict) and view.get("kind") == "rollout":
            out.append((job, view))
    return out


@lru_cache(maxsize=HISTORY_RUNS)
def _read_view(path: str, mtime_ns: int) -> Any:
    """A result's view.json, parsed once per version (the estimate is asked on every change of the form)."""
    return json.loads(Path(path).read_text())


def _mapping_key(mapping: dict[str, Any] | None) -> str:
    return json.dumps(dict(sorted((mapping or {}).items())))


def _learn(hist: _History, job: Job, view: dict[str, Any], run: PlannedRun) -> None:
    summ = (view.get("summary") or {}).get("modes") or {}
    modes = view.get("modes") or {}
    cfg = view.get("config") or {}
    n_seeds = max(1, len((view.get("seeds") or {}).get("sample_seeds") or [0]))
    where = f"measured in rollout job {job.id}"
    same_policy = view.get("policy") == run.policy
    if same_policy and hist.policy_ms_per_nfe is None:
        pol_s = sum(s.get("policy_s_total") or 0.0 for s in summ.values())
        nfe = sum(s.get("nfe_total") or 0.0 for s in summ.values())
        if nfe > 0 and pol_s > 0:
            hist.policy_ms_per_nfe = Cost(1000 * pol_s / nfe, f"{where} ({view.get('vector')} envs side by side)")
    steps_like = (cfg.get("action_steps") or (view.get("checkpoint") or {}).get("action_steps")) == run.action_steps
    if same_policy and steps_like and cfg.get("max_steps") == run.max_steps and hist.calls_per_episode is None:
        calls = sum(s.get("calls") or 0 for s in summ.values())
        eps = sum(s.get("episodes") or 0 for s in summ.values())
        if eps:
            hist.calls_per_episode = Cost(calls / eps, where)
    if view.get("env") == run.task and hist.sim_ms_per_step is None:
        sims = [(s.get("ms_per_step") or {}).get("sim") for s in summ.values()]
        sims = [x for x in sims if isinstance(x, int | float) and x > 0]
        if sims:
            hist.sim_ms_per_step = Cost(sum(sims) / len(sims), where)
    if hist.overhead is None and job.started_at and job.finished_at and isinstance(view.get("wall_s"), int | float):
        extra = (job.finished_at - job.started_at).total_seconds() - float(view["wall_s"])
        if extra > 0:
            hist.overhead = Cost(extra, f"{where} (its time outside the episodes)")
    artifacts = {c.get("name"): c.get("artifact") for c in view.get("classifiers") or []}
    for name, s in summ.items():
        mode = modes.get(name) or {}
        kind = s.get("kind") or mode.get("kind")
        if kind not in ("adaptive", "oracle", "random", "matched") or not s.get("calls"):
            continue
        ref = mode.get("reference") or ""
        art = artifacts.get(mode.get("classifier") if kind == "adaptive" else ref.partition(":")[2]) or ""
        if kind == "adaptive" and art and art not in hist.classifier_ms:
            ms = 1000 * ((s.get("classifier_s_total") or 0.0) + (s.get("frame_s_total") or 0.0))
            hist.classifier_ms[art] = Cost(ms / (s["calls"] / n_seeds), where)
        key = (kind, art if kind != "oracle" else "", _mapping_key(mode.get("mapping")))
        if same_policy and key not in hist.label_nfe and s.get("nfe_per_call"):
            hist.label_nfe[key] = Cost(float(s["nfe_per_call"]), where)


def _history(db: Database, settings: Settings, run: PlannedRun) -> _History:
    hist = _History()
    for job, view in _views(db, settings):
        _learn(hist, job, view, run)
    return hist


def _label_shares(metrics: dict[str, Any] | None) -> dict[str, float]:
    """Each label's share of the artifact's held-out frames (what the classifier will mostly see)."""
    m = metrics or {}
    per = (m.get(m.get("held_out_split") or "test") or {}).get("per_class") or {}
    support = {k: float(v.get("support") or 0) for k, v in per.items() if isinstance(v, dict)}
    total = sum(support.values())
    return {k: v / total for k, v in support.items()} if total else {}


def _label_nfe(mode: PlannedMode, run: PlannedRun, hist: _History) -> Cost:
    key = (mode.kind, (mode.artifact or "") if mode.kind != "oracle" else "", mode.mapping_key or "")
    if key in hist.label_nfe:
        return hist.label_nfe[key]
    mapping = mode.mapping or {}
    shares = _label_shares(run.artifacts.get(mode.artifact or "")) if mode.artifact else {}
    if not shares and run.artifacts:
        shares = _label_shares(next(iter(run.artifacts.values())))
    shares = {k: v for k, v in shares.items() if k in mapping}
    if shares:
        total = sum(shares.values())
        value = sum(mapping[k] * v / total for k, v in shares.items())
        return Cost(value, "the mapping weighted by the labels' shares of the classifier's held-out frames")
    value = sum(mapping.values()) / len(mapping) if mapping else 1.0
    return Cost(value, "the mapping's mean over its labels (no label shares known)")


def _classifier_ms(art: str, run: PlannedRun, hist: _History, frame: Cost) -> Cost:
    if art in hist.classifier_ms:
        return hist.classifier_ms[art]
    lat = (run.artifacts.get(art) or {}).get("latency") or {}
    median = lat.get("median_ms")
    if isinstance(median, int | float):
        return Cost(float(median) + frame.value, f"the manifest's latency per frame + {frame.source}")
    return Cost(DEFAULT_CLASSIFIER_MS + frame.value, f"default: {DEFAULT_CLASSIFIER_MS} ms a frame + {frame.source}")


def _fmt_duration(seconds: float) -> str:
    s = int(math.ceil(seconds))
    if s < 60:
        return f"about {s} s"
    m, s = divmod(s, 60)
    if m < 60:
        return f"about {m} min {s:02d} s"
    h, m = divmod(m, 60)
    return f"about {h} h {m:02d} min"


def estimate(db: Database, settings: Settings, run: PlannedRun) -> dict[str, Any]:
    """Seconds the planned run will take on one worker, mode by mode, with the source of every cost."""
    hist = _history(db, settings, run)
    base = DEFAULT_COSTS.get(run.task, DEFAULT_COSTS["pusht"])
    pol = hist.policy_ms_per_nfe or base["policy_ms_per_nfe"]
    calls = hist.calls_per_episode
    if calls is None:
        calls = base["calls_per_episode"]
        if run.max_steps is not None:  # a cut-short run: at most its step limit's calls
            limit = math.ceil(run.max_steps / run.action_steps)
            calls = Cost(min(calls.value, limit), f"at most {run.max_steps} steps / {run.action_steps} actions "
                                                  f"a call" if limit < calls.value else calls.source)
    sim = hist.sim_ms_per_step or base["sim_ms_per_step"]
    overhead = hist.overhead or DEFAULT_OVERHEAD
    video = base["video_ms_per_step"]
    runs = run.episodes * run.inference_seeds
    rows, clf_costs = [], {}
    for mode in run.modes:
        nfe = Cost(float(mode.nfe), "the triple's NFE") if mode.nfe is not None else _label_nfe(mode, run, hist)
        policy_s = runs * calls.value * nfe.value * pol.value / 1000
        clf_s = 0.0
        if mode.kind == "adaptive" and mode.artifact:
            c = clf_costs.setdefault(mode.artifact, _classifier_ms(mode.artifact, run, hist, base["frame_ms"]))
            clf_s = runs * calls.value * c.value / 1000
        sim_s = runs * calls.value * run.action_steps * sim.value / 1000
        video_s = min(run.videos, run.episodes) * calls.value * run.action_steps * video.value / 1000
        rows.append({"mode": mode.name, "title": mode.title, "runs": runs, "calls_per_episode": round(calls.value, 2),
                     "nfe_per_call": round(nfe.value, 2), "nfe_source": nfe.source, "policy_s": round(policy_s, 2),
                     "classifier_s": round(clf_s, 2), "sim_s": round(sim_s, 2), "video_s": round(video_s, 2),
                     "seconds": round(policy_s + clf_s + sim_s + video_s, 2)})
    total = overhead.value + sum(r["seconds"] for r in rows)
    return {
        "seconds": round(total, 1), "text": _fmt_duration(total), "modes": rows,
        "costs": {"policy_ms_per_nfe": pol.as_dict(), "calls_per_episode": calls.as_dict(),
                  "sim_ms_per_step": sim.as_dict(), "video_ms_per_step": video.as_dict(),
                  "overhead_s": overhead.as_dict(),
                  "classifier_ms_per_call": {k: v.as_dict() for k, v in clf_costs.items()}},
        "formula": "per mode: episodes x inference seeds x calls per episode x (NFE per call x policy ms per NFE "
                   "+ classifier ms per call [adaptive] + actions per call x simulator ms per step) + video "
                   "episodes x calls x actions x video ms per step; plus the job's start-up and result files",
        "note": "one worker, once it has picked the job up; a loaded machine runs slower",
    }
