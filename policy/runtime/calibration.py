"""Mapping calibration: the cheapest triple per label that keeps success within a tolerance of all-max.

For each label L of the base mapping, the candidate triples (the ablation grid, cheapest first) are tried
with L mapped to the candidate and every other label at the max triple; the first candidate whose success on
the VALIDATION seeds is at least the floor (all-max success - tolerance) is L's new triple. A candidate's run
stops as soon as its verdict is certain (enough successes, or too many failures): the same verdict as the
full run at a fraction of its cost; its evidence then lists the episodes it ran. Labels come from the
classifier that will use the mapping (or the oracle phase when no classifier is given), through the same
controller as an adaptive rollout. Validation seeds must not overlap the test seeds (100000.. by default).

`margin_se` > 0 raises the floor by that many standard errors of a difference of two success rates over the
validation episodes (at the all-max rate, smoothed as (k + 1) / (n + 2) so that a perfect baseline still has
an error; never above the all-max rate itself), so that a candidate passes within the tolerance with some
confidence, not by luck of the seeds: at 50 episodes and 97% success one episode is 2 points, and a candidate
5 points worse passes a 2-point tolerance about two times in five; at 150 episodes with margin_se 1 (the floor
is then all-max's own rate), about one time in fifty, and one as good as all-max three times in five.

A label the label source never produced during the all-max run keeps its base triple (nothing was learned
about it); a label for which no cheaper candidate passes keeps the max triple. With `min_share`, a label seen
on fewer than that fraction of the all-max run's calls skips its search and takes the cheapest candidate:
with so few calls its candidates' runs (each with every other label at max, the costliest runs of a
calibration) differ by sampling noise, not by the candidate; the whole-mapping check and its back-off (which
`min_share` requires) decide its triple in runs that cost far less.

With `verify`, the calibrated mapping is finally run as a whole on the same seeds, because the per-label test
does not promise that the savings add up. Below the floor it backs off in rounds (`back_off`): each label's
next rung is tried in turn, the least added compute first (the batched calls that carry the label x added
NFE, `_backoff_steps`; labels never seen at max last), and the first whole mapping that passes is kept. When
none passes, the step that won back the most successes is kept and the next round starts from it, so a climb
that buys no success is not paid for. A costlier step must beat every cheaper one by more than
`backoff_slack` episodes (default 1): the runs share their seeds, and a difference of an episode between two
whole mappings is noise (a paired test would not call even two significant). A label's ladder (`_next_rung`)
climbs from its chosen triple through the grid's step counts of the same solver, mode and last step (when the
grid has none above it, of the same solver and mode), with its base triple and the max triple as rungs too.
All labels at max is the all-max run itself, so the back-off ends with a mapping that passed on the
validation seeds; `evidence["backoff"]` lists every step tried, its round, its result and whether it was
kept. A label the current whole mapping's run never produced gets no rung when the labels cannot depend on
the mapping (no confidence fallback, no smoothing): its climb would repeat the run step for step.

With `journal` (a file path), every finished run is recorded (policy.runtime.journal) and a rerun of the
same configuration replays the recorded runs instead of making them: an interrupted calibration (a killed
worker, a stopped benchmark) resumes at the run it was in, and ends with the same mapping and evidence
(`evidence["replayed_runs"]` says how many came from the file). The calibrate job keeps its journal where a
requeued attempt finds it.

The library returns the mapping and the evidence; writing it as a new mapping version of the artifact
(`classifiers.artifact.update_mapping`) is the app's job (`dasip calibrate`).
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from policy.runtime.config import CalibrationConfig, CheckpointInfo, check_horizons
from policy.runtime.controller import ClassifierSource, Controller, OracleSource
from policy.runtime.errors import RuntimeConfigError
from policy.runtime.journal import RunJournal, run_key, tensor_digest
from policy.runtime.modes import ABLATION_GRID
from policy.runtime.protocol import ClassifierSpec
from policy.runtime.results import code_version, now_iso
from policy.runtime.rollout import EnvFactory, _check, _make_envs, run_episodes
from policy.runtime.shards import reference_stats
from policy.triple import Triple
from policy.vocab import LAST_STEPS

Progress = Callable[[float, str], None]
ShouldStop = Callable[[], bool]


def _candidates(grid: list[Triple], base: Triple, max_triple: Triple) -> list[Triple]:
    pool = {t for t in [*grid, base] if t.nfe < max_triple.nfe}
    return sorted(pool, key=lambda t: (t.nfe, t.mode == "sde", LAST_STEPS.index(t.last), str(t)))


def _reaches(success_rate: float, floor: float) -> bool:
    return success_rate >= floor - 1e-12  # a rate of k / n equal to the floor passes despite float rounding


def search_label(candidates: list[Triple], evaluate: Callable[[Triple], Mapping[str, Any]], floor: float,
                 ) -> tuple[Triple | None, list[dict[str, Any]]]:
    """Try `candidates` in order; the first whose success_rate reaches `floor` wins (None: none did)."""
    tried: list[dict[str, Any]] = []
    for cand in candidates:
        r = evaluate(cand)
        # a run stopped as soon as its verdict was certain says so itself ("passed")
        ok = bool(r["passed"]) if "passed" in r else _reaches(r["success_rate"], floor)
        tried.append({"triple": str(cand), "nfe": cand.nfe, **{k: v for k, v in r.items() if k != "label_calls"},
                      "within_tolerance": ok})
        if ok:
            return cand, tried
    return None, tried


def _next_rung(cur: Triple, base: Triple, max_t: Triple, grid: Sequence[Triple]) -> Triple | None:
    """The cheapest rung above `cur`: more steps of its own solver, mode and last step, its base, or max.
    When the grid has no more steps of that family, more steps of the same solver and mode with another last
    step: a label whose base triple is outside the grid (1:euler:ode against a grid of Euler-last triples)
    climbs that grid's steps instead of jumping to max, whose call would join most control steps."""
    def above(triples: Sequence[Triple]) -> list[Triple]:
        return [t for t in triples if cur.nfe < t.nfe <= max_t.nfe]
    family = above([t for t in grid if (t.solver, t.mode, t.last) == (cur.solver, cur.mode, cur.last)])
    kin = family or above([t for t in grid if (t.solver, t.mode) == (cur.solver, cur.mode)])
    return min([*kin, *above([base, max_t])], key=lambda t: (t.nfe, t != base, str(t)), default=None)


def _batched_calls(calls: int, total: int, vector: int) -> float:
    """Expected batched policy calls that carry a label seen on `calls` of `total` calls, with `vector` envs
    stepped together: one call per group of envs sharing a triple, so a label pays for a control step as
    soon as one env has it (probability 1 - (1 - share)^vector), and a run has about total / vector steps."""
    if total <= 0 or calls <= 0:
        return 0.0
    share = min(calls / total, 1.0)
    return (total / vector) * (1.0 - (1.0 - share) ** vector)


def _backoff_steps(chosen: Mapping[str, Triple], base: Mapping[str, Triple], max_t: Triple,
                   calls_at_max: Mapping[str, int], grid: Sequence[Triple] = (), vector: int = 1,
                   ) -> list[tuple[float, str, Triple]]:
    """Every label's next rung as (added compute, label, rung), the least added compute first; without a grid
    the ladder is chosen -> base -> max. Added compute = batched calls carrying the label (`_batched_calls`)
    x added NFE: with one env (vector 1) that is calls x added NFE; with 50 envs a label on 4% of the calls
    is in 87% of the control steps, and its climb to max costs nearly a max call at each. Labels never
    produced in the all-max run come last: their climb looks free, but a whole run to try it is not, and it
    can win back only what noise gives."""
    total = sum(int(v) for v in calls_at_max.values())
    steps = []
    for lab, cur in chosen.items():
        up = _next_rung(cur, base[lab], max_t, grid)
        if up is not None:
            carried = _batched_calls(int(calls_at_max.get(lab, 0)), total, max(int(vector), 1))
            steps.append((round(carried * (up.nfe - cur.nfe), 3), lab, up))
    return sorted(steps, key=lambda s: (not calls_at_max.get(s[1], 0), s[0], s[1]))


def back_off(chosen: dict[str, Triple], base: Mapping[str, Triple], max_t: Triple, calls_at_max: Mapping[str, int],
             whole: Callable[[Mapping[str, Triple], str], Mapping[str, Any]], grid: Sequence[Triple] = (),
             vector: int = 1, slack: int = 1, skip_unused: bool = False,
             ) -> tuple[Mapping[str, Any], list[dict[str, Any]]]:
    """Run the whole mapping; while it fails, one round of `_backoff_steps` (in place, see the module doc):
    the first step that passes is kept, else the cheapest whose successes are within `slack` of the best.

    `skip_unused`: labels that the current mapping's whole run never produced (its `label_calls`) get no rung,
    because their climb would replay that run episode for episode. Only valid when the labels do not depend on
    the mapping's costs (no confidence fallback, no smoothing): the caller says so."""
    result = whole(chosen, "calibrated mapping, all labels")
    steps: list[dict[str, Any]] = []
    rounds = 0
    while not result["passed"]:
        options = _backoff_steps(chosen, base, max_t, calls_at_max, grid, vector)
        used = result.get("label_calls")
        if skip_unused and used:
            options = [o for o in options if used.get(o[1], 0) > 0]
        if not options:  # everything at max: nothing left to give back
            break
        rounds += 1
        tried: list[tuple[float, dict[str, Any], Mapping[str, Any], str, Triple]] = []  # (successes, ...)
        for added, lab, up in options:
            r = whole({**chosen, lab: up}, f"back-off round {rounds}: {lab} -> {up}, all labels")
            step = {"round": rounds, "label": lab, "from": str(chosen[lab]), "to": str(up), "added_compute": added,
                    **{k: v for k, v in r.items() if k != "label_calls"}, "kept": False}
            steps.append(step)
            tried.append((r.get("n_success", r.get("success_rate") or 0), step, r, lab, up))
            if r["passed"]:
                break
        # the one that passed, else the cheapest (tried first) within `slack` successes of the most won back
        best = max(t[0] for t in tried)
        _, step, result, lab, up = tried[-1] if tried[-1][2]["passed"] else next(
            t for t in tried if t[0] >= best - slack)
        step["kept"] = True
        chosen[lab] = up
    return result, steps


def flat_search(grid: Sequence[Triple], combined: Mapping[str, Any],
                evaluate: Callable[[Triple, bool], Mapping[str, Any]], default_actions: int = 1) -> dict[str, Any]:
    """The cheapest single triple that passes the floor with every label mapped to it, compared with the
    calibrated mapping's whole run (`combined`) on NFE per episode (NFE per call x calls per episode).

    `evaluate(t, full)` runs every label at t; the search runs stop once their verdict is certain, and the one
    that passes is then run on every episode (`full`), because an early stop keeps the quick successes and
    would understate its calls per episode. Candidates are tried cheapest first while their NFE per call is
    below twice the mapping's: a uniform budget dearer per call would have to finish episodes in half the
    calls to tie. `won`: the flat mapping costs no more, so the classifier adds nothing for this policy.
    A grid triple with its own horizon counts its NFE per call scaled by default_actions / its actions (a call
    that executes twice the actions is made about half as often), for the order and the limit alike."""
    mapping_cost = float(combined["nfe_per_call"]) * float(combined["calls_per_episode"])
    limit = 2 * float(combined["nfe_per_call"])

    def per_call(t: Triple) -> float:  # NFE per call at the default horizon's call rate
        return t.nfe * default_actions / t.actions_for(default_actions)
    tried: list[dict[str, Any]] = []
    for t in sorted({t for t in grid if per_call(t) < limit},
                    key=lambda t: (per_call(t), t.mode == "sde", t.last, str(t))):
        r = evaluate(t, False)
        tried.append({"triple": str(t), "nfe": t.nfe, **{k: v for k, v in r.items() if k != "label_calls"}})
        if not r["passed"]:
            continue
        full = evaluate(t, True)
        cost = t.nfe * float(full["calls_per_episode"])
        won = bool(full["passed"]) and cost <= mapping_cost
        return {"triple": str(t), "cost_nfe_per_episode": cost, "mapping_cost_nfe_per_episode": mapping_cost,
                "full_run": {k: v for k, v in full.items() if k != "label_calls"}, "won": won, "tried": tried,
                "note": ("one triple for every label does as well at no more compute: the classifier adds nothing "
                         "for this policy, and the mapping is flat") if won else
                        "the calibrated mapping is cheaper than the cheapest flat mapping that passes"}
    return {"triple": None, "cost_nfe_per_episode": None, "mapping_cost_nfe_per_episode": mapping_cost,
            "won": False, "tried": tried,
            "note": "no single triple below twice the mapping's NFE per call passed the floor"}


def _nfe_per_episode(run: Mapping[str, Any]) -> float:
    return float(run["nfe_per_call"]) * float(run["calls_per_episode"])


def horizon_search(chosen: dict[str, Triple], horizons: Sequence[int], calls_at_max: Mapping[str, int],
                   combined: Mapping[str, Any], whole: Callable[[Mapping[str, Triple], str], Mapping[str, Any]],
                   ) -> tuple[Mapping[str, Any], list[dict[str, Any]]]:
    """Each label's execution horizon, in place: labels in order of their calls in the all-max run (most
    first: the biggest savings), each horizon of `horizons` longest first (fewest calls); a whole-mapping run
    with the label at that horizon is kept when it passes the floor at less NFE per episode than the current
    mapping's run, and the label's search ends there. Bounded: at most labels x horizons whole runs. Labels
    the all-max run never produced are not tried (nothing can be learned about them). 0 in `horizons`
    stands for the policy's default. Returns the last kept whole run and every step tried."""
    steps: list[dict[str, Any]] = []
    labels = sorted((lab for lab in chosen if calls_at_max.get(lab, 0) > 0), key=lambda lab: -calls_at_max[lab])
    for lab in labels:
        for n in sorted(set(horizons), reverse=True):
            cand = chosen[lab].with_action_steps(n)
            if cand == chosen[lab]:
                continue
            r = whole({**chosen, lab: cand}, f"horizon: {lab} -> {cand}, all labels")
            cheaper = _nfe_per_episode(r) < _nfe_per_episode(combined)
            kept = bool(r["passed"]) and cheaper
            steps.append({"label": lab, "from": str(chosen[lab]), "to": str(cand),
                          **{k: v for k, v in r.items() if k != "label_calls"},
                          "nfe_per_episode": _nfe_per_episode(r), "cheaper": cheaper, "kept": kept})
            if kept:
                chosen[lab], combined = cand, r
                break
    return combined, steps


def floor_of(n_success: int, n: int, tolerance: float, margin_se: float) -> float:
    """The success rate a candidate must reach: all-max rate - tolerance + margin_se x the standard error of a
    difference of two independent rates over n episodes each, at the smoothed all-max rate; never above the
    all-max rate itself (a candidate that does as well as all-max on these seeds passes)."""
    p = (n_success + 1) / (n + 2)
    rate = n_success / n
    return min(rate, rate - tolerance + margin_se * math.sqrt(2 * p * (1 - p) / n))


def _needed(floor: float, total: int) -> int:
    """Successes of `total` episodes that reach `floor` (a rate k / n equal to it counts despite rounding)."""
    return max(0, math.ceil(floor * total - 1e-9))


def _fingerprint(c: CalibrationConfig, plan: Any, spec: ClassifierSpec | None, seeds: Sequence[int],
                 max_t: Triple) -> dict[str, Any]:
    """What a run's result depends on besides its mapping and needed successes (the grid, tolerance, margin,
    min_share and back-off slack only choose which runs are made, so a calibration that changes them reuses
    the runs). The envs stepped together are min(vector, episodes), as `calibrate` makes them."""
    return {
        "env": c.env, "policy": tensor_digest(plan.policy.state_dict()),
        "action_steps": plan.policy.config.n_action_steps,
        "classifier": None if spec is None else {"source": spec.source, "kind": spec.kind, "env": spec.env,
                                                 "classes": list(spec.classifier.classes)},
        "seeds": [seeds[0], seeds[-1]], "sample_seeds": list(plan.inference_seeds),  # the journals' key
        "vector": min(c.vector, c.episodes),
        "max_triple": str(max_t), "confidence_threshold": c.confidence_threshold, "smoothing": c.smoothing,
        "hold": c.hold, "hold_up": c.hold_up, "frame_size": c.frame_size, "max_steps": c.max_steps,
        "device": str(c.device),
        # only when on: journals written before the option still match
        **({k: v for k, v in plan.escalation().items() if v is not None}),
    }


def _controller(c: CalibrationConfig, plan: Any, classifier: ClassifierSpec | None,
                mapping: Mapping[str, Triple]) -> Controller:
    """The controller of one validation run: the classifier's labels (or the oracle's) through `mapping`."""
    source: Any = ClassifierSource(classifier.classifier, c.frame_size) if classifier is not None else OracleSource()
    return Controller(plan.policy, source=source, mapping=mapping, max_triple=plan.max_triple,
                      confidence_threshold=c.confidence_threshold, smoothing=c.smoothing, hold=c.hold,
                      hold_up=c.hold_up, record_phase=False, escalate=plan.escalate,
                      escalate_triple=plan.escalate_triple)


def _certain(need: int | None, total: int, records: Sequence[Mapping[str, Any]], more: tuple[int, int] = (0, 0),
             ) -> bool:
    """The run's verdict (>= `need` successes of `total`) is settled by these records (+ `more` = (successes,
    episodes) counted elsewhere, e.g. by sibling shards)."""
    if need is None:
        return False
    k = sum(bool(e["success"]) for e in records) + more[0]
    n = len(records) + more[1]
    return k >= need or (n - k) > total - need


def slim(episode: Mapping[str, Any]) -> dict[str, Any]:
    """What a calibration keeps of an episode (a shard sends these back, not the per-step logs)."""
    return {k: episode[k] for k in ("seed", "sample_seed", "success", "steps", "calls", "nfe", "labels")}


def run_calibration_shard(config: CalibrationConfig | Mapping[str, Any], policy: Any,
                          classifier: ClassifierSpec | None, mapping: Mapping[str, str], *,
                          need: int | None = None, total: int | None = None,
                          others: Callable[[], tuple[int, int]] | None = None,
                          on_episode: Callable[[list[dict[str, Any]]], None] | None = None,
                          env_factory: EnvFactory | None = None, should_stop: ShouldStop | None = None,
                          ) -> list[dict[str, Any]]:
    """One shard of one validation run: `config`'s seeds (the shard's) with `mapping`; slim episode records.

    With `need` (successes of the whole run's `total` episodes that pass), the shard stops once the verdict
    is certain from its own episodes plus `others()` = (successes, episodes) of its sibling shards so far, as
    the unsharded run stops. `on_episode(records so far)` after every episode (siblings read the tally)."""
    c = CalibrationConfig.parse(config)
    plan = _check(c.rollout(), policy, [classifier] if classifier else [], env_factory,
                  classifier_field="classifier")
    if c.threads is not None:
        torch.set_num_threads(c.threads)
    ctl = _controller(c, plan, classifier, {k: Triple.parse(v) for k, v in mapping.items()})
    seeds = list(range(c.seed, c.seed + c.episodes))
    whole = total if total is not None else len(seeds) * len(plan.inference_seeds)
    done: list[dict[str, Any]] = []

    def decided(records: list[dict[str, Any]]) -> bool:
        now = [*done, *records]
        if on_episode is not None:
            on_episode([slim(e) for e in now])
        return _certain(need, whole, now, others() if others is not None else (0, 0))

    envs = _make_envs(c.rollout(), plan.policy, min(c.vector, c.episodes), env_factory)
    try:
        for s in plan.inference_seeds:
            done += run_episodes(ctl, envs, seeds, s, title="shard", should_stop=should_stop, decided=decided)
            if decided([]):
                break
    finally:
        for env in envs:
            with contextlib.suppress(Exception):
                env.close()
    return [slim(e) for e in done]


RunsVia = Callable[[Mapping[str, Triple], "int | None", str], Sequence[Mapping[str, Any]]]


class _Runs:
    """The calibration's validation runs: one mapping over every validation episode (or until the verdict
    against a floor is certain), replayed from the journal when it holds the run, counted for the progress."""

    def __init__(self, c: CalibrationConfig, plan: Any, classifier: ClassifierSpec | None, seeds: list[int],
                 envs: list[Any], journal: RunJournal | None, tell: Progress, should_stop: ShouldStop | None,
                 runs_via: RunsVia | None, labels: int) -> None:
        self.c, self.plan, self.classifier, self.seeds, self.envs = c, plan, classifier, seeds, envs
        self.journal, self.tell, self.should_stop, self.runs_via = journal, tell, should_stop, runs_via
        self.total = len(seeds) * len(plan.inference_seeds)
        self.done = 0
        # progress = runs done / (runs done + runs still expected): a label's search usually ends at its first
        # candidates, so counting every candidate would crawl and then jump; this rises with each run and each
        # finished label, and the back-off's rounds (of unknown length) keep one run expected until they end
        self.labels_left = labels

    def fraction(self) -> float:
        return min(self.done / (self.done + self.labels_left + int(self.c.verify)), 0.999)

    def __call__(self, mapping: Mapping[str, Triple], what: str, floor: float | None = None) -> dict[str, Any]:
        """All validation episodes; with `floor`, stop as soon as success >= floor is certain either way."""
        need = None if floor is None else _needed(floor, self.total)
        if need == 0:  # all-max success is within the tolerance of zero: every candidate passes unseen
            self.done += 1
            self.tell(self.fraction(), f"{what}: passes without a run (needs 0 successes)")
            return {"success_rate": None, "n_success": 0, "episodes": 0, "nfe_per_call": None, "label_calls": {},
                    "passed": True, "needed_successes": 0}
        key = run_key(mapping, need)
        replay = self.journal.get(key) if self.journal is not None else None
        if replay is not None:
            self.done += 1
            self.tell(self.fraction(), f"{what}: {replay['n_success']}/{replay['episodes']} successes (replayed "
                                       "from the journal)")
            return dict(replay)
        episodes = self._episodes(mapping, need, what)
        self.done += 1
        out = self._summary(episodes, need)
        k, n = out["n_success"], out["episodes"]
        self.tell(self.fraction(), f"{what}: {k}/{n} successes" +
                  ("" if need is None else f" (needed {need} of {self.total}: {'pass' if k >= need else 'fail'})"))
        if self.journal is not None:
            self.journal.record(key, out)
        return out

    def _episodes(self, mapping: Mapping[str, Triple], need: int | None, what: str) -> list[dict[str, Any]]:
        if self.runs_via is not None:  # shards elsewhere run the episodes (policy/runtime/shards.py)
            return list(self.runs_via(mapping, need, what))
        ctl = _controller(self.c, self.plan, self.classifier, mapping)
        episodes: list[dict[str, Any]] = []

        def decided(records: list[dict[str, Any]]) -> bool:
            return _certain(need, self.total, episodes + records)

        for s in self.plan.inference_seeds:
            episodes += run_episodes(ctl, self.envs, self.seeds, s, title=what, should_stop=self.should_stop,
                                     decided=decided)
            if decided([]):
                break
        return episodes

    def _summary(self, episodes: list[dict[str, Any]], need: int | None) -> dict[str, Any]:
        n = len(episodes)
        k = int(sum(e["success"] for e in episodes))
        calls = sum(e["calls"] for e in episodes)
        out: dict[str, Any] = {"success_rate": k / n if n == self.total else None, "n_success": k, "episodes": n,
                               "nfe_per_call": sum(e["nfe"] for e in episodes) / max(calls, 1),
                               "calls_per_episode": calls / max(n, 1),
                               "label_calls": reference_stats(episodes)["labels"]}
        if need is not None:
            out["passed"] = k >= need
            out["needed_successes"] = need
        return out


def _search_labels(c: CalibrationConfig, run: _Runs, base: Mapping[str, Triple], max_t: Triple,
                   grid: list[Triple], baseline: Mapping[str, Any], floor: float,
                   ) -> tuple[dict[str, Triple], dict[str, Any]]:
    """Each label's cheapest candidate within the floor, the other labels at max: (chosen, evidence)."""
    all_max = dict.fromkeys(base, max_t)
    evidence: dict[str, Any] = {}
    chosen: dict[str, Triple] = {}
    calls_at_max = max(sum(baseline["label_calls"].values()), 1)
    for lab in base:
        observed = int(baseline["label_calls"].get(lab, 0))
        share = observed / calls_at_max
        cands = _candidates(grid, base[lab], max_t)
        entry: dict[str, Any] = {"base": str(base[lab]), "observed_calls": observed, "share": share,
                                 "skipped": False, "tried": []}
        if not c.search_triples:
            chosen[lab] = base[lab]
            entry["reason"] = "search_triples off: the base triple is kept"
        elif observed == 0:
            chosen[lab] = base[lab]
            entry["reason"] = "never produced on the validation seeds at max: the base triple is kept"
        elif share < c.min_share:
            chosen[lab] = cands[0] if cands else max_t
            entry["skipped"] = True
            entry["reason"] = (f"{share:.1%} of the calls at max, under min_share {c.min_share:g}: search "
                               "skipped, the cheapest candidate taken (the whole-mapping check decides)")
        else:
            pick, entry["tried"] = search_label(
                cands, lambda cand, lab=lab: run({**all_max, lab: cand}, f"{lab} -> {cand}", floor), floor)
            chosen[lab] = pick or max_t
            entry["reason"] = (f"cheapest candidate within {c.tolerance:g} of all-max success" if pick
                               else "no cheaper candidate stayed within the tolerance: the max triple is kept")
        entry["chosen"] = str(chosen[lab])
        evidence[lab] = entry
        run.labels_left -= 1
    return chosen, evidence


@dataclass
class _Verified:
    """What the whole-mapping checks of a calibration found (all None without `verify`)."""

    chosen: dict[str, Triple]
    combined: dict[str, Any] | None = None
    backoff: list[dict[str, Any]] | None = None
    horizons: list[dict[str, Any]] | None = None
    flat: dict[str, Any] | None = None


def _verify(c: CalibrationConfig, run: _Runs, chosen: dict[str, Triple], evidence: dict[str, Any],
            base: Mapping[str, Triple], max_t: Triple, grid: list[Triple], baseline: Mapping[str, Any],
            floor: float, horizons: list[int], default_actions: int) -> _Verified:
    """Run the chosen mapping whole; back off labels while it falls below the floor, then try longer
    horizons per label and one flat triple for every label. `evidence` is updated with each change."""
    out = _Verified(chosen)
    if not c.verify:
        return out

    def whole(mapping: Mapping[str, Triple], what: str) -> dict[str, Any]:
        r = run(mapping, what)  # every episode: the whole mapping's success is reported, not just a verdict
        return {**r, "passed": _reaches(r["success_rate"], floor)}

    # without fallback or smoothing a label is the source's alone, so an unproduced label's climb is a no-op
    # (the oracle never says E during a Push-T episode: each round climbed E and replayed the same run)
    out.combined, out.backoff = back_off(chosen, base, max_t, baseline["label_calls"], whole, grid,
                                         vector=min(c.vector, c.episodes), slack=c.backoff_slack,
                                         skip_unused=c.confidence_threshold is None and c.smoothing == "none")
    for step in out.backoff:
        if step["kept"]:
            evidence[step["label"]]["chosen"] = step["to"]
            evidence[step["label"]]["reason"] = "backed off: the whole mapping fell below the floor on the " \
                                                "validation seeds"
    if horizons and out.combined is not None and out.combined["passed"]:
        run.labels_left = 1  # the horizon runs' number depends on their results
        out.combined, out.horizons = horizon_search(chosen, horizons, baseline["label_calls"], out.combined, whole)
        run.labels_left = 0
        for step in out.horizons:
            if step["kept"]:
                evidence[step["label"]]["chosen"] = step["to"]
                evidence[step["label"]]["reason"] += f"; horizon {step['to']}: passes the floor at less NFE per episode"
    if c.flat and out.combined is not None:
        labels = list(base)

        def every_label(t: Triple, full: bool) -> dict[str, Any]:
            if full:
                return whole(dict.fromkeys(labels, t), f"every label -> {t}, all episodes")
            return run(dict.fromkeys(labels, t), f"every label -> {t}", floor)

        flat_grid = [*grid, *(t.with_action_steps(n) for n in horizons for t in grid)]
        out.flat = flat_search(flat_grid, out.combined, every_label, default_actions)
        if out.flat["won"]:
            out.chosen = dict.fromkeys(labels, Triple.parse(out.flat["triple"]))
            for entry in evidence.values():
                entry["chosen"] = out.flat["triple"]
                entry["reason"] = "flat: one triple for every label is as cheap as the calibrated mapping"
    return out


def calibrate(config: CalibrationConfig | Mapping[str, Any], policy: Any, classifier: ClassifierSpec | None = None,
              *, journal: str | os.PathLike[str] | None = None, env_factory: EnvFactory | None = None,
              progress: Progress | None = None, should_stop: ShouldStop | None = None,
              runs_via: RunsVia | None = None) -> dict[str, Any]:
    """Search every label's cheapest triple within `tolerance` of all-max success; returns mapping + evidence.

    `policy`: a loaded policy or its checkpoint folder; `classifier`: whose labels pick the triples (None:
    the oracle phase, with `config.mapping` as the base); `journal`: a file of finished runs (a rerun of an
    interrupted calibration replays them); `env_factory`: builds the environments instead of make_env.
    With `flat` (and `verify`) one triple for every label is a candidate too (`flat_search`): when it is as
    cheap, the mapping returned is flat and `evidence["flat"]["won"]` says the classifier adds nothing.
    `runs_via(mapping, need, what)`: runs one validation run elsewhere (in shards: `run_calibration_shard` on
    each, pooled) and returns its episodes (at least `slim` records); the search is the same.
    """
    c = CalibrationConfig.parse(config)
    if classifier is None and c.mapping is None:
        raise RuntimeConfigError("mapping: give a base mapping (or a classifier, whose mapping is the base)")
    rc = c.rollout()
    plan = _check(rc, policy, [classifier] if classifier else [], env_factory, classifier_field="classifier")
    if c.threads is not None:
        torch.set_num_threads(c.threads)
    base = dict(plan.clf_mappings[classifier.name]) if classifier else dict(plan.run_mapping)
    max_t = plan.max_triple
    default_actions = int(plan.policy.config.n_action_steps)
    check_horizons(plan, CheckpointInfo.of(plan.policy.config), c.horizons, override=c.mapping is not None,
                   classifier_field="classifier")
    # a horizon equal to the policy's default is the default (one run, one name)
    horizons = [0 if n == default_actions else n for n in (c.horizons or [])]
    grid = [Triple.parse(t) for t in c.grid] if c.grid is not None else list(ABLATION_GRID)
    seeds = list(range(c.seed, c.seed + c.episodes))
    try:
        journal_ = RunJournal(journal, _fingerprint(c, plan, classifier, seeds, max_t)) if journal is not None else None
    except OSError as exc:
        raise RuntimeConfigError(f"journal: cannot use {journal}: {exc}") from None
    # shards make their own environments
    envs = _make_envs(rc, plan.policy, min(c.vector, c.episodes), env_factory) if runs_via is None else []
    tell = progress or (lambda fraction, message: None)
    run = _Runs(c, plan, classifier, seeds, envs, journal_, tell, should_stop, runs_via, len(base))
    started = time.perf_counter()
    try:
        baseline = run(dict.fromkeys(base, max_t), "all labels at max")
        floor = floor_of(baseline["n_success"], run.total, c.tolerance, c.margin_se)
        chosen, evidence = _search_labels(c, run, base, max_t, grid, baseline, floor)
        found = _verify(c, run, chosen, evidence, base, max_t, grid, baseline, floor, horizons, default_actions)
    finally:
        for env in envs:
            with contextlib.suppress(Exception):
                env.close()
    tell(1.0, "done")
    return _report(c, policy, plan, classifier, seeds, run, base, max_t, grid, baseline, floor, evidence, found,
                   wall_s=time.perf_counter() - started)


def _report(c: CalibrationConfig, policy: Any, plan: Any, classifier: ClassifierSpec | None, seeds: list[int],
            run: _Runs, base: Mapping[str, Triple], max_t: Triple, grid: list[Triple], baseline: dict[str, Any],
            floor: float, evidence: dict[str, Any], found: _Verified, wall_s: float) -> dict[str, Any]:
    """The calibration document (docs/runtime.md, "Calibration")."""
    test = range(c.test_seed, c.test_seed + c.test_episodes)
    return {
        "format": "dasip-calibration", "format_version": 1, "created_at": now_iso(), "code_version": code_version(),
        "env": c.env, "checkpoint": str(policy) if isinstance(policy, str | os.PathLike) else None,
        "classifier": classifier.describe() if classifier else None,
        "label_source": "classifier" if classifier else "oracle",
        "seeds": {"validation": seeds, "sample_seeds": plan.inference_seeds,
                  "test_avoided": [test.start, test.stop - 1] if len(test) else []},
        "tolerance": c.tolerance, "min_share": c.min_share, "margin_se": c.margin_se,
        "horizon_candidates": c.horizons, "search_triples": c.search_triples,
        "backoff_slack": c.backoff_slack, "floor": floor,
        "needed_successes": _needed(floor, run.total), "episodes_per_run": run.total,
        "base_mapping": {k: str(v) for k, v in base.items()}, "max_triple": str(max_t),
        "grid": [str(t) for t in grid],
        "mapping": {k: str(v) for k, v in found.chosen.items()},
        "baseline": baseline, "labels": evidence, "combined": found.combined, "backoff": found.backoff,
        "horizons": found.horizons, "flat": found.flat,
        "options": {"confidence_threshold": c.confidence_threshold, "smoothing": c.smoothing, "hold": c.hold,
                    "hold_up": c.hold_up, "frame_size": c.frame_size,
                    "action_steps": plan.policy.config.n_action_steps, **plan.escalation()},
        "runs": run.done, "replayed_runs": run.journal.replayed if run.journal is not None else 0,
        "wall_s": wall_s,
    }
