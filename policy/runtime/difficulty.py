"""A difficulty signal from the policy itself: where does the costly triple change what happens?

For recorded episodes (an episode store with `sim_state` and `state` per step: `dasip difficulty record`,
`dasip demo record`), every `every`-th step is put back into a simulator (`env.restore(sim_state)`, the
observation history from the store) and played twice for `horizon` steps, once with the cheap triple and once
with the costly one, with the same noise (call j of inference seed k at episode i, step t draws from the
generator of (k, i, t, j), whatever the triple). What is measured per frame, averaged over the inference seeds:

- `divergence_px`: the mean distance between the two first-call action chunks (the actions executed);
- `cheap_reward`, `costly_reward`: the best reward reached within the horizon (Push-T: coverage / 0.95,
  clipped to 1), and `cheap_success`, `costly_success`: the share of seeds that reached success;
- `gain`: costly_reward - cheap_reward, the outcome the budget buys from this state.

The label is `H` (needs the budget) when the gain exceeds `threshold` (default 0.02: two points of reward,
about 1.9 points of coverage, within 1.6 s of Push-T), else `L`; with `share` the top share of frames by gain
are H instead (a quantile, for comparisons at a fixed budget share). `soft_H` is the share of inference seeds
whose own gain exceeds the threshold (each seed a simulated annotator). Rows, the file format and how the
labels are used: docs/runtime.md, "The difficulty signal".
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BeforeValidator, Field, model_validator

from policy.atomic import atomic_path
from policy.configs import Config, FieldError
from policy.runtime.errors import RuntimeConfigError
from policy.triple import Triple, TripleText

FORMAT = "dasip-difficulty"
FORMAT_VERSION = 1
CLASSES = ("L", "H")  # L: the cheap triple does as well from here; H: the costly triple does better
SOURCE = "machine:difficulty"
RESTORE_TOLERANCE = 0.5  # observation units (Push-T: px); a larger error means the store is not this simulator's
CSV_FIELDS = ("store", "episode", "episode_name", "step", "env_seed", "split", "label", "soft_L", "soft_H",
              "oracle_phase", "phase_budget", "gain", "divergence_px", "cheap_reward", "costly_reward",
              "cheap_success", "costly_success", "source")
Progress = Callable[[float, str], None]


class DifficultyError(RuntimeConfigError):
    """A difficulty measurement that cannot run, or a labels file that cannot be read: one line."""


def _seeds(value: Any) -> Any:
    return [value] if isinstance(value, int) and not isinstance(value, bool) else value


class DifficultyConfig(Config):
    """The settings of one difficulty measurement (the CLI's options, `measure_difficulty`'s config)."""

    error = DifficultyError

    cheap: TripleText = Field("1:euler:ode", description="the cheap triple")
    costly: TripleText = Field("100:heun:sde:tweedie", description="the costly triple")
    every: int = Field(4, ge=1, le=1000, description="measure every N-th step of each episode")
    horizon: int = Field(16, ge=1, le=1000, description="steps played from each state with each triple")
    inference_seeds: Annotated[list[int], BeforeValidator(_seeds)] = Field(
        [0, 1], min_length=1, max_length=20, description="noise seeds; each plays both triples from every frame")
    episodes: list[Annotated[int, Field(ge=0)]] | None = Field(
        None, description="store episode indices to measure (default: all)")
    max_episodes: int | None = Field(None, ge=1, description="measure at most the first N of those episodes")
    threshold: float = Field(0.02, ge=0.0, le=1.0, description="gain in best reward over the horizon above which "
                             "a frame is labelled H (needs the budget)")
    share: float | None = Field(None, gt=0.0, lt=1.0, description="label the top share of frames by gain H "
                                "instead of using the threshold")
    split_seed: int = Field(0, ge=0, description="seed of the episode-level train/val/test split in the file")
    batch: int = Field(256, ge=1, le=100000, description="states played side by side in one batched call")
    action_steps: int | None = Field(None, ge=1, description="actions executed per call (default: the checkpoint's)")
    threads: int | None = Field(1, ge=1, le=256, description="torch threads (None: leave as is)")

    @model_validator(mode="after")
    def _episodes_unique(self) -> DifficultyConfig:
        if self.episodes is not None and len(set(self.episodes)) != len(self.episodes):
            raise FieldError("episodes", f"an episode is listed twice in {self.episodes}")
        return self


@dataclass(frozen=True)
class _Frame:
    episode: int  # store episode index
    step: int  # step within the episode
    row: int  # row in the store's concatenated arrays


# ------------------------------------------------------------------------------------------- checks


def open_store(store: Any) -> Any:
    """An EpisodeStore, or the store at a path; DifficultyError when it cannot serve a measurement."""
    from policy.episodes import EpisodeFormatError, EpisodeStore

    if not isinstance(store, str | Path):
        return store
    try:
        return EpisodeStore.open(store)
    except EpisodeFormatError as exc:
        raise DifficultyError(f"store: {exc}") from None


def check_store(store: Any, task: str | None = None) -> str:
    """The store's task; refuses a store without sim_state/state, or of another task than `task`."""
    missing = [k for k in ("sim_state", "state") if k not in store.keys]
    if missing:
        raise DifficultyError(f"store {store.path}: no {' or '.join(missing)} array (a store recorded by "
                              "'dasip difficulty record' or 'dasip demo record' keeps the simulator state)")
    env = store.attrs.get("env") or task
    if not env:
        raise DifficultyError(f"store {store.path}: its attrs name no env")
    if task is not None and env != task:
        raise DifficultyError(f"store {store.path}: episodes of {env!r}, the policy is for {task!r}")
    from policy.envs import TaskError, layout_size

    try:
        need = layout_size(env)
    except TaskError as exc:
        raise DifficultyError(f"store {store.path}: {exc}") from None
    width = int(np.prod(store.array("sim_state").shape[1:]))
    if width != need:
        raise DifficultyError(f"store {store.path}: sim_state has {width} values a step, {env} needs {need}")
    return str(env)


def _frames(store: Any, cfg: DifficultyConfig) -> list[_Frame]:
    chosen = list(range(store.n_episodes)) if cfg.episodes is None else list(cfg.episodes)
    bad = [i for i in chosen if i >= store.n_episodes]
    if bad:
        raise DifficultyError(f"episodes: {bad} not in the store ({store.n_episodes} episodes)")
    if cfg.max_episodes is not None:
        chosen = chosen[: cfg.max_episodes]
    out = []
    for i in chosen:
        sl = store.episode_slice(i)
        out += [_Frame(i, t, sl.start + t) for t in range(0, sl.stop - sl.start, cfg.every)]
    return out


# ------------------------------------------------------------------------------------------- playing


def _generator(seed: int, frame: _Frame, call: int) -> Any:
    import torch

    state = np.random.SeedSequence([int(seed), frame.episode, frame.step, call]).generate_state(1, np.uint64)[0]
    return torch.Generator().manual_seed(int(state))


@dataclass
class _Branch:
    first: np.ndarray  # (B, Ta, A) the first call's executed actions
    best: np.ndarray  # (B,) best reward within the horizon
    success: np.ndarray  # (B,) bool
    restore_error: float  # largest |restored observation - recorded observation|


def _play(policy: Any, envs: Sequence[Any], store: Any, rows: Sequence[tuple[_Frame, int]], triple: Triple,
          horizon: int) -> _Branch:
    """Restore every row's state and play `horizon` steps at `triple` (one batched call per chunk)."""
    from policy.runtime.grouping import sample_group

    n_obs = policy.config.n_obs_steps
    sim, states = store.load(["sim_state"])["sim_state"], store.load(["state"])["state"]
    hist, err = [], 0.0
    for env, (frame, _) in zip(envs, rows, strict=False):
        # a fresh simulator first: contact caches left by the previous play would make the two plays of one
        # state differ by ~1e-4 of reward; after a reset both triples start from the very same simulator
        env.reset(0)
        obs = env.restore(np.asarray(sim[frame.row], np.float64))
        err = max(err, float(np.abs(np.asarray(obs["state"], np.float64) - states[frame.row]).max()))
        hist.append(list(store.window("state", frame.episode, frame.step - n_obs + 1, n_obs)))
    b = len(rows)
    best, success = np.zeros(b), np.zeros(b, bool)
    alive, done_steps, first, call = np.ones(b, bool), 0, None, 0
    while done_steps < horizon and alive.any():
        idx = np.flatnonzero(alive)
        gens = [_generator(rows[i][1], rows[i][0], call) for i in idx]
        chunk = sample_group(policy, np.stack([np.stack(hist[i]) for i in idx]), triple, gens).actions
        if first is None:
            first = chunk
        for j, i in enumerate(idx):
            for a in chunk[j][: horizon - done_steps]:
                obs, reward, done, info = envs[i].step(a)
                best[i] = max(best[i], float(reward))
                hist[i] = [*hist[i][1:], obs["state"]]
                if done:
                    alive[i], success[i] = False, bool(info.get("success", envs[i].success))
                    break
        done_steps += chunk.shape[1]
        call += 1
    assert first is not None
    return _Branch(first, best, success, err)


def measure_difficulty(config: DifficultyConfig | Mapping[str, Any], policy: Any, store: Any, *,
                       progress: Progress | None = None) -> dict[str, Any]:
    """Play the cheap and the costly triple from every measured frame; the labels document (see `write_labels`).

    `policy`: a loaded SIPPolicy or its checkpoint folder; `store`: an EpisodeStore or its folder.
    """
    import torch

    from policy.envs import TaskError, make_env
    from policy.modeling_sip import with_action_steps
    from policy.runtime.results import code_version, now_iso
    from policy.runtime.rollout import load_policy

    cfg = DifficultyConfig.parse(config)
    cheap, costly = Triple.parse(cfg.cheap), Triple.parse(cfg.costly)
    ckpt = str(policy) if isinstance(policy, str | Path) else None
    store = open_store(store)
    loaded = with_action_steps(load_policy(policy), cfg.action_steps, DifficultyError)
    task = check_store(store, loaded.config.task)
    frames = _frames(store, cfg)
    if not frames:
        raise DifficultyError("episodes: nothing to measure")
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    rows = [(f, s) for f in frames for s in cfg.inference_seeds]
    try:  # no step limit: a restored state is played for the horizon whatever its step counter says
        envs = [make_env(task, max_steps=10**9) for _ in range(min(cfg.batch, len(rows)))]
    except TaskError as exc:
        raise DifficultyError(f"env: {exc}") from None
    tell = progress or (lambda fraction, message: None)
    per_row: dict[str, list[np.ndarray]] = {k: [] for k in ("div", "cheap", "costly", "cheap_ok", "costly_ok")}
    err, t0 = 0.0, time.perf_counter()
    try:
        for start in range(0, len(rows), len(envs)):
            part = rows[start:start + len(envs)]
            a = _play(loaded, envs, store, part, cheap, cfg.horizon)
            b = _play(loaded, envs, store, part, costly, cfg.horizon)
            err = max(err, a.restore_error, b.restore_error)
            if err > RESTORE_TOLERANCE:
                raise DifficultyError(f"store {store.path}: a restored state differs from its recorded observation "
                                      f"by {err:.3g} (recorded with another simulator or layout?)")
            per_row["div"].append(np.linalg.norm(a.first - b.first, axis=-1).mean(axis=1))
            per_row["cheap"].append(a.best)
            per_row["costly"].append(b.best)
            per_row["cheap_ok"].append(a.success)
            per_row["costly_ok"].append(b.success)
            done = start + len(part)
            tell(done / len(rows), f"{done}/{len(rows)} states x seeds played")
    finally:
        for env in envs:
            env.close()
    values = {k: np.concatenate(v).reshape(len(frames), len(cfg.inference_seeds)) for k, v in per_row.items()}
    out_rows = _rows(store, frames, values, cfg)
    doc = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "created_at": now_iso(), "code_version": code_version(),
        "env": task, "store": {"path": str(store.path), "name": Path(store.path).name, "episodes": store.n_episodes},
        "checkpoint": ckpt, "config": cfg.model_dump(mode="json"), "classes": list(CLASSES),
        "measure": {"cheap": str(cheap), "costly": str(costly), "horizon": cfg.horizon,
                    "action_steps": loaded.config.n_action_steps, "restore_max_error": err,
                    "wall_s": time.perf_counter() - t0, "states": len(frames), "plays": 2 * len(rows)},
        "rows": out_rows,
    }
    return relabel(doc, threshold=cfg.threshold, share=cfg.share)


def _rows(store: Any, frames: Sequence[_Frame], v: Mapping[str, np.ndarray], cfg: DifficultyConfig
          ) -> list[dict[str, Any]]:
    from policy.envs import oracle

    name = Path(store.path).name
    phase_letters = store.phase_letters
    phases = store.load(["phase"])["phase"] if "phase" in store.keys else None
    splits = episode_split(sorted({f.episode for f in frames}), cfg.split_seed)
    out = []
    for n, f in enumerate(frames):
        gain_k = v["costly"][n] - v["cheap"][n]
        info = store.episodes[f.episode]
        letter = (phase_letters[int(phases[f.row])] if phases is not None
                  else oracle.phase(store.attrs.get("env"), store.load(["sim_state"])["sim_state"][f.row]))
        out.append({
            "store": name, "episode": f.episode, "episode_name": f"{name}/ep{f.episode:04d}", "step": f.step,
            "env_seed": info.seed, "split": splits[f.episode], "oracle_phase": letter,
            "gain": float(gain_k.mean()), "gains": [float(g) for g in gain_k],
            "divergence_px": float(v["div"][n].mean()),
            "cheap_reward": float(v["cheap"][n].mean()), "costly_reward": float(v["costly"][n].mean()),
            "cheap_success": float(v["cheap_ok"][n].mean()), "costly_success": float(v["costly_ok"][n].mean()),
            "source": SOURCE,
        })
    return out


def episode_split(episodes: Sequence[int], seed: int = 0) -> dict[int, str]:
    """Episode -> train / val / test (25% test, 15% validation, seeded), the split a snapshot would give."""
    order = [episodes[i] for i in np.random.default_rng(seed).permutation(len(episodes))]
    n_test = round(0.25 * len(order))
    n_val = max(1, round(0.15 * len(order))) if len(order) > 2 else 0
    return {e: "test" if k < n_test else "val" if k < n_test + n_val else "train" for k, e in enumerate(order)}


def relabel(doc: dict[str, Any], *, threshold: float | None = None, share: float | None = None) -> dict[str, Any]:
    """The labels of `doc`'s rows from a gain threshold or a top share (the measurements stay as they are)."""
    rows = doc["rows"]
    if threshold is None:
        threshold = float(doc.get("rule", {}).get("threshold", 0.02))
    if share is not None:
        if not 0 < share < 1:
            raise DifficultyError(f"share: must lie strictly between 0 and 1, got {share}")
        order = sorted(range(len(rows)), key=lambda i: (-rows[i]["gain"], -rows[i]["divergence_px"], i))
        top = set(order[: math.ceil(share * len(rows))])
        needs = [i in top for i in range(len(rows))]
    else:
        needs = [r["gain"] > threshold for r in rows]
    for r, h in zip(rows, needs, strict=True):
        # each inference seed votes with its own gain; a top-share labelling has no per-seed rule: hard votes
        gains = r.get("gains") or [r["gain"]]
        soft_h = float(h) if share is not None else float(np.mean([g > threshold for g in gains]))
        r.update(label="H" if h else "L", soft_H=soft_h, soft_L=1.0 - soft_h,
                 phase_budget=r["oracle_phase"] + ("+" if h else "-"))
    doc["rule"] = {"measure": "gain", "threshold": threshold, "share": share}
    doc["summary"] = summarise(rows)
    return doc


def summarise(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Overall and per oracle phase: frames, share labelled H, mean gain and divergence, both success shares."""
    def stats(part: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        if not part:
            return {"frames": 0}
        mean = lambda k: float(np.mean([r[k] for r in part]))  # noqa: E731
        return {"frames": len(part), "share_H": float(np.mean([r["label"] == "H" for r in part])),
                "mean_gain": mean("gain"), "mean_divergence_px": mean("divergence_px"),
                "cheap_success": mean("cheap_success"), "costly_success": mean("costly_success"),
                "share_costly_worse": float(np.mean([r["gain"] < -1e-9 for r in part]))}

    letters = sorted({r["oracle_phase"] for r in rows}, key=lambda c: ("INGSCE" + c).index(c))
    return {"all": stats(rows), "by_phase": {c: stats([r for r in rows if r["oracle_phase"] == c]) for c in letters}}


# ------------------------------------------------------------------------------------------- the file


def write_labels(doc: Mapping[str, Any], path: str | Path) -> list[Path]:
    """PATH.json (the whole document) and PATH.csv (one row per frame, CSV_FIELDS), each written atomically."""
    path = Path(path)
    base = path.with_suffix("") if path.suffix in (".json", ".csv") else path
    jpath, cpath = base.with_name(base.name + ".json"), base.with_name(base.name + ".csv")
    with atomic_path(jpath) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in doc["rows"]:
        writer.writerow({k: _csv_value(r[k]) for k in CSV_FIELDS})
    with atomic_path(cpath) as tmp:
        tmp.write_text(buf.getvalue())
    return [jpath, cpath]


def _csv_value(value: Any) -> Any:
    return f"{value:.6g}" if isinstance(value, float) else value


_INT_FIELDS = ("episode", "step")
_FLOAT_FIELDS = ("soft_L", "soft_H", "gain", "divergence_px", "cheap_reward", "costly_reward", "cheap_success",
                 "costly_success")


def read_labels(path: str | Path) -> dict[str, Any]:
    """A labels document from PATH.json, or its rows from PATH.csv (then without measure and config)."""
    path = Path(path)
    if not path.is_file():
        raise DifficultyError(f"{path}: no such labels file")
    if path.suffix == ".csv":
        return _read_csv(path)
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DifficultyError(f"{path}: not a JSON labels file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise DifficultyError(f"{path}: not a {FORMAT} file (format {doc.get('format') if isinstance(doc, dict) else None!r})")
    if doc.get("format_version") != FORMAT_VERSION:
        raise DifficultyError(f"{path}: format_version {doc.get('format_version')!r}, this code reads {FORMAT_VERSION}")
    return doc


def _read_csv(path: Path) -> dict[str, Any]:
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        missing = [k for k in CSV_FIELDS if k not in (reader.fieldnames or [])]
        if missing:
            raise DifficultyError(f"{path}: missing column(s) {', '.join(missing)}")
        rows = []
        for n, raw in enumerate(reader, start=2):
            try:
                row: dict[str, Any] = dict(raw)
                row.update({k: int(raw[k]) for k in _INT_FIELDS})
                row.update({k: float(raw[k]) for k in _FLOAT_FIELDS})
                row["env_seed"] = int(raw["env_seed"]) if raw["env_seed"] not in ("", "None") else None
            except ValueError as exc:
                raise DifficultyError(f"{path}, line {n}: {exc}") from None
            if row["label"] not in CLASSES:
                raise DifficultyError(f"{path}, line {n}: label {row['label']!r} is not one of {', '.join(CLASSES)}")
            rows.append(row)
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "classes": list(CLASSES), "rows": rows}


# ------------------------------------------------------------------------------------------- training frames


def labelled_frames(doc: Mapping[str, Any], store: Any, *, target: str = "budget", frame_size: int = 96
                    ) -> dict[str, Any]:
    """The fields of `classifiers.LabelledFrames` for the labelled frames (images, targets, split, classes,
    episodes): `target` "budget" trains L/H (soft targets from the seeds' votes), "phase" the oracle phases of
    the same frames. Frames are the store's `img` when it has that size, else rendered from the sim_state."""
    if target not in ("budget", "phase"):
        raise DifficultyError(f"target: must be budget or phase, got {target!r}")
    store = open_store(store)
    rows = list(doc["rows"])
    if not rows:
        raise DifficultyError("labels: no rows")
    images = _images(store, rows, frame_size)
    if target == "budget":
        classes = list(CLASSES)
        targets = np.array([[r["soft_L"], r["soft_H"]] for r in rows], np.float64)
    else:
        classes = sorted({r["oracle_phase"] for r in rows}, key="INGSCE".index)
        targets = np.array([classes.index(r["oracle_phase"]) for r in rows])
    return {"images": images, "targets": targets, "split": [r["split"] for r in rows], "classes": classes,
            "episodes": [r["episode_name"] for r in rows]}


def _images(store: Any, rows: Sequence[Mapping[str, Any]], size: int) -> np.ndarray:
    index = {}
    for i in range(store.n_episodes):
        index[i] = store.episode_slice(i).start
    if "img" in store.image_keys and tuple(store.array("img").shape[1:3]) == (size, size):
        img = store.array("img")
        return np.stack([np.asarray(img[index[r["episode"]] + r["step"]]) for r in rows])
    from policy.envs import make_env

    env = make_env(check_store(store))
    sim = store.array("sim_state")
    try:
        out = []
        for r in rows:
            env.restore(np.asarray(sim[index[r["episode"]] + r["step"]], np.float64))
            out.append(env.render(size))
    finally:
        env.close()
    return np.stack(out)
