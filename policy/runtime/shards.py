"""Shards: one rollout run or one calibration run split into rectangles of env seeds x inference seeds.

Every episode is a pure function of its (inference seed, env seed) pair and the settings (its sampler noise and
its random labels come from generators of that pair, policy/runtime/grouping.py), so a run split into shards
and pooled again has the unsplit run's episodes, in its order. Two things do not split by themselves:

- the random and matched modes follow their reference mode's label counts and NFE over *all* episodes. A
  sharded rollout therefore runs in two phases: the shards run every other mode (`phase="base"`), the pooled
  reference counts (`reference_stats`, sums over episodes) are handed to a second round of shards that run
  only random and matched (`phase="derived"`);
- batched policy calls group the episodes that step together: grouped rows equal one-by-one calls only up to
  float32 rounding. With `vector=1` (or `batched=False`) the grouping is the same in every shard and the pooled
  result equals the unsharded run episode by episode; otherwise an episode can end differently, which
  `compare_episodes` counts.

    shards = plan_shards(cfg.seed, cfg.episodes, cfg.inference_seeds, 4)
    parts = [run_rollouts(shard_config(cfg, s), ckpt, specs, phase="base") for s in shards]
    pooled, notes = pool_results(parts, [s.name for s in shards])

Nothing here imports torch: the shards run wherever the caller sends them (`sharded_rollouts`,
`calibration_runs` take the function that runs a batch of shards).

`pool_results` is also what bench/pool_results.py uses to join runs made on disjoint seeds by hand.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from policy.atomic import write_text_atomic
from policy.runtime.config import CalibrationConfig, RolloutConfig, RunSettings
from policy.runtime.results import summarise

RunsVia = Callable[[Mapping[str, Any], "int | None", str], list[dict[str, Any]]]

C = TypeVar("C", bound=RunSettings)
# what must agree for two runs' episodes to be one sample (seeds may differ: that is the point)
SAME = ("env", "mapping", "max_triple", "options")
# fields of an episode record that are measured time, not behaviour (they differ between any two runs)
TIME_FIELDS = ("policy_s", "classifier_s", "frame_s", "sim_s")
SIGNIFICANT = 9  # digits of a float two runs of one episode agree on


class PoolError(ValueError):
    """Results that cannot be pooled (another configuration or checkpoint, shared episodes); says which."""


@dataclass(frozen=True)
class Shard:
    """Env seeds seed .. seed + episodes - 1, each run once per inference seed of `inference_seeds`."""

    index: int
    seed: int
    episodes: int
    inference_seeds: tuple[int, ...]

    @property
    def name(self) -> str:
        seeds = ",".join(map(str, self.inference_seeds))
        return f"shard {self.index + 1}: env seeds {self.seed}..{self.seed + self.episodes - 1} x inference {seeds}"

    @property
    def units(self) -> int:
        return self.episodes * len(self.inference_seeds)


def _split(n: int, parts: int) -> list[tuple[int, int]]:
    """(offset, count) of `parts` contiguous, nearly equal pieces of range(n)."""
    base, extra = divmod(n, parts)
    out, at = [], 0
    for i in range(parts):
        count = base + (1 if i < extra else 0)
        out.append((at, count))
        at += count
    return out


def plan_shards(seed: int, episodes: int, inference_seeds: Sequence[int], n: int) -> list[Shard]:
    """About `n` shards of (env seeds x inference seeds): env seeds are split first (contiguous ranges), the
    inference seeds too only when there are fewer env seeds than shards. Never more shards than episodes."""
    if n < 1:
        raise ValueError(f"shards: must be at least 1, got {n}")
    seeds = list(inference_seeds)
    by_env = min(n, episodes)
    by_seed = min(len(seeds), max(1, math.ceil(n / by_env)))
    out: list[Shard] = []
    for s_at, s_count in _split(len(seeds), by_seed):
        for e_at, e_count in _split(episodes, by_env):
            out.append(Shard(len(out), seed + e_at, e_count, tuple(seeds[s_at:s_at + s_count])))
    return out


def shard_config(cfg: C, shard: Shard) -> C:
    """The run's settings restricted to one shard (same model, other seeds)."""
    return cfg.model_copy(update={"seed": shard.seed, "episodes": shard.episodes,
                                  "inference_seeds": list(shard.inference_seeds)})


# ------------------------------------------------------------------------------------------------ pooling


def reference_stats(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """What random and matched take from their reference mode's episodes: label counts, calls, NFE and the
    actions its calls executed (their horizons, summed; None when a log lacks them).

    Counts add up over disjoint episodes, so the stats of pooled shards are those of the whole run."""
    labels: dict[str, int] = {}
    for e in episodes:
        for lab, n in (e.get("labels") or {}).items():
            labels[lab] = labels.get(lab, 0) + int(n)
    horizons = [(e.get("log") or {}).get("actions") for e in episodes]
    return {"labels": dict(sorted(labels.items())), "calls": int(sum(e["calls"] for e in episodes)),
            "nfe": int(sum(e["nfe"] for e in episodes)),
            "actions": None if any(h is None for h in horizons) else int(sum(sum(h) for h in horizons))}




def _same(key: str, a: Any, b: Any) -> bool:
    if key == "options":  # an option added later is stored as None by newer runs and missing from older ones
        a, b = ({o: v for o, v in (x or {}).items() if v is not None} for x in (a, b))
    return bool(a == b)


def _contiguous(seeds: Sequence[int]) -> bool:
    return bool(seeds) and list(seeds) == list(range(seeds[0], seeds[0] + len(seeds)))


def pool_results(results: Sequence[Mapping[str, Any]], names: Sequence[str], *, require_max: bool = True,
                 ) -> tuple[dict[str, Any], list[str]]:
    """Join rollout results of one configuration made on disjoint (inference seed, env seed) pairs.

    Every mode's episodes are joined in the unsplit run's order (inference seeds in the first run's order, then
    the ones the others add, then env seed) and the summary is recomputed from all of them, so the paired
    interval and McNemar's test use every episode. Modes missing from a run, or whose fixed triple differs
    between runs (matched picks its triple from each run's own reference), are left out with a note. Raises
    PoolError when the runs differ in configuration or checkpoint, or share an episode."""
    if not results:
        raise PoolError("nothing to pool")
    first = results[0]
    notes: list[str] = []
    for r, name in zip(results[1:], names[1:], strict=True):
        for k in SAME:
            if not _same(k, r.get(k), first.get(k)):
                raise PoolError(f"{name}: {k} differs from {names[0]}'s ({r.get(k)!r} vs {first.get(k)!r})")
        if r["checkpoint"].get("path") != first["checkpoint"].get("path"):
            raise PoolError(f"{name}: another checkpoint ({r['checkpoint'].get('path')})")
    sample_seeds: list[int] = []
    for r in results:
        sample_seeds += [int(s) for s in r["seeds"]["sample_seeds"] if int(s) not in sample_seeds]
    rank = {s: i for i, s in enumerate(sample_seeds)}
    modes: dict[str, Any] = {}
    for mode in first["order"]:
        if any(mode not in r["modes"] for r in results):
            notes.append(f"{mode}: not in every run, left out")
            continue
        triples = {r["modes"][mode].get("triple") for r in results}
        if len(triples) > 1:
            notes.append(f"{mode}: its triple differs between runs ({', '.join(map(str, sorted(triples)))}), left out")
            continue
        episodes = [e for r in results for e in r["modes"][mode]["episodes"]]
        keys = [(int(e["sample_seed"]), int(e["seed"])) for e in episodes]
        if len(set(keys)) != len(keys):
            raise PoolError(f"{mode}: the runs share episodes (the same inference and env seed): pool disjoint "
                            "seeds only")
        episodes.sort(key=lambda e: (rank[int(e["sample_seed"])], int(e["seed"])))
        modes[mode] = {**first["modes"][mode], "episodes": episodes,
                       "wall_s": sum(r["modes"][mode].get("wall_s", 0.0) for r in results)}
    if require_max and "max" not in modes:
        raise PoolError("no max mode in every run: nothing to compare with")
    env_seeds = sorted({int(s) for r in results for s in r["seeds"]["env"]})
    pooled = {k: v for k, v in first.items() if k not in ("summary", "phase")}
    config = dict(first.get("config") or {})
    if _contiguous(env_seeds):  # the pooled run is the run these settings describe
        config.update(seed=env_seeds[0], episodes=len(env_seeds), inference_seeds=sample_seeds)
    pooled.update({"pooled_from": list(names), "code_versions": sorted({r.get("code_version", "") for r in results}),
                   "config": config, "seeds": {"env": env_seeds, "sample_seeds": sample_seeds},
                   "order": list(modes), "modes": modes,
                   "wall_s": sum(float(r.get("wall_s") or 0.0) for r in results)})
    pooled["summary"] = summarise(pooled)
    return pooled, notes


def join_phases(base: Mapping[str, Any], derived: Mapping[str, Any] | None) -> dict[str, Any]:
    """The base phase's pooled result with the derived phase's modes (random, matched) added after them, as
    the unsharded run orders them; the summary is recomputed."""
    out = {k: v for k, v in base.items() if k not in ("summary", "derived", "phase")}
    if derived is not None:
        out["modes"] = {**base["modes"], **derived["modes"]}
        out["order"] = [*base["order"], *derived["order"]]
        out["wall_s"] = float(base.get("wall_s") or 0.0) + float(derived.get("wall_s") or 0.0)
    out["summary"] = summarise(out)
    return out


def _rounded(value: Any) -> Any:
    if isinstance(value, float):
        return float(f"{value:.{SIGNIFICANT}g}")
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    return value


def behaviour(episode: Mapping[str, Any]) -> dict[str, Any]:
    """An episode record without its measured times (what two runs of one episode must agree on), its floats
    (coverage, confidence) to SIGNIFICANT digits: an environment is reused from episode to episode, and its
    physics carries last-digit differences from the episodes it ran before."""
    out = {k: _rounded(v) for k, v in episode.items() if k not in (*TIME_FIELDS, "log", "video")}
    out["log"] = {k: _rounded(v) for k, v in (episode.get("log") or {}).items() if k not in TIME_FIELDS}
    return out


def compare_episodes(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, Any]:
    """Episode by episode, two results of one configuration (e.g. sharded vs not): per mode, how many
    episodes behave identically (success, steps, NFE, every logged decision), how many ended differently
    (success or steps) and which are missing from either; `first_difference` shows the first episode that
    differs, field by field."""
    out: dict[str, Any] = {"modes": {}, "identical": True}
    for mode in dict.fromkeys([*a["order"], *b["order"]]):
        ea = {(e["sample_seed"], e["seed"]): e for e in a["modes"].get(mode, {}).get("episodes", [])}
        eb = {(e["sample_seed"], e["seed"]): e for e in b["modes"].get(mode, {}).get("episodes", [])}
        both = sorted(set(ea) & set(eb))
        same = 0
        for key in both:
            x, y = behaviour(ea[key]), behaviour(eb[key])
            if x == y:
                same += 1
            elif "first_difference" not in out:  # what a reader needs to see why
                out["first_difference"] = {"mode": mode, "episode": list(key), "fields": {
                    k: [str(x.get(k))[:300], str(y.get(k))[:300]] for k in sorted(set(x) | set(y))
                    if x.get(k) != y.get(k)}}
        ended = sum((ea[k]["success"], ea[k]["steps"]) != (eb[k]["success"], eb[k]["steps"]) for k in both)
        row = {"episodes": len(both), "identical": same, "ended_differently": ended,
               "missing": len(set(ea) ^ set(eb))}
        out["modes"][mode] = row
        out["identical"] = out["identical"] and same == len(both) and not row["missing"]
    return out


# ------------------------------------------------------------------------------------------------ orchestration

# A batch of shard runs handed to whatever runs them (local processes, jobs on the queue), results in order.
RolloutTask = tuple[RolloutConfig, str, "Mapping[str, Mapping[str, Any]] | None"]  # (settings, phase, references)
RunRollouts = Callable[[list[RolloutTask]], list[dict[str, Any]]]
CalibrationTask = tuple[CalibrationConfig, dict[str, str], "int | None", int]  # (settings, mapping, need, total)
RunCalibrations = Callable[[list[CalibrationTask]], list[list[dict[str, Any]]]]


def sharded_rollouts(cfg: RolloutConfig, n: int, run: RunRollouts) -> dict[str, Any]:
    """A rollout run in about `n` shards: the base phase, then (when the run has random or matched modes) the
    derived phase with the pooled reference counts; the pooled result has the unsharded run's modes in its
    order, plus `shards` (each shard's seeds and wall time per phase) and `pool_notes`."""
    shards = plan_shards(cfg.seed, cfg.episodes, cfg.inference_seeds, n)
    names = [s.name for s in shards]
    base = run([(shard_config(cfg, s), "base", None) for s in shards])
    pooled, notes = pool_results(base, names, require_max=False)
    derived_modes = dict(base[0].get("derived") or {})
    second = None
    if derived_modes:
        refs = {ref: reference_stats(pooled["modes"][ref]["episodes"]) for ref in sorted(set(derived_modes.values()))}
        parts = run([(shard_config(cfg, s), "derived", refs) for s in shards])
        second, more = pool_results(parts, names, require_max=False)
        notes += more
    out = join_phases(pooled, second)
    out["shards"] = [{"seed": s.seed, "episodes": s.episodes, "inference_seeds": list(s.inference_seeds),
                      "wall_s": [float(base[i].get("wall_s") or 0.0)]
                      + ([float(parts[i].get("wall_s") or 0.0)] if second is not None else [])}
                     for i, s in enumerate(shards)]
    out["pool_notes"] = notes
    return out


def calibration_runs(c: CalibrationConfig, n: int, run: RunCalibrations) -> RunsVia:
    """`calibrate(..., runs_via=...)`: every validation run of the calibration in about `n` shards, pooled
    into the unsharded run's episode order."""
    shards = plan_shards(c.seed, c.episodes, c.inference_seeds, n)
    total = c.episodes * len(c.inference_seeds)
    rank = {int(s): i for i, s in enumerate(c.inference_seeds)}

    def runs_via(mapping: Mapping[str, Any], need: int | None, what: str) -> list[dict[str, Any]]:
        as_text = {k: str(v) for k, v in mapping.items()}
        parts = run([(shard_config(c, s), as_text, need, total) for s in shards])
        episodes = [e for part in parts for e in part]
        return sorted(episodes, key=lambda e: (rank[int(e["sample_seed"])], int(e["seed"])))

    return runs_via


def shard_videos(cfg: RolloutConfig, shard: RolloutConfig, video: bool = True) -> tuple[bool, int | None]:
    """(videos on, video_episodes) of a shard: the episodes the unsharded run films (its first inference seed,
    the first `video_episodes` env seeds of every mode)."""
    if not video or shard.inference_seeds[0] != cfg.inference_seeds[0]:
        return False, None
    if cfg.video_episodes is None:
        return True, None
    left = cfg.video_episodes - (shard.seed - cfg.seed)
    return left > 0, max(0, min(left, shard.episodes))


class FileTally:
    """The shards of one calibration run tell each other their (successes, episodes) through small files in
    one folder (a shared data dir, or a temporary folder for local processes), so each stops as soon as the
    whole run's verdict is certain. A stale count is still true: every episode is deterministic."""

    def __init__(self, folder: Path, name: str) -> None:
        self.folder = Path(folder)
        self.mine = self.folder / f"{name}.json"

    def record(self, records: Sequence[Mapping[str, Any]]) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        data = {"k": sum(bool(e["success"]) for e in records), "n": len(records)}
        write_text_atomic(self.mine, json.dumps(data))

    def others(self) -> tuple[int, int]:
        k = n = 0
        for path in self.folder.glob("*.json"):
            if path == self.mine:
                continue
            try:
                data = json.loads(path.read_text())
            except (OSError, ValueError):
                continue  # being replaced: counted at the next look
            k, n = k + int(data.get("k", 0)), n + int(data.get("n", 0))
        return k, n
