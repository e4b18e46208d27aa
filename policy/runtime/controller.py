"""The adaptive controller: per control step, frame -> label probabilities -> label -> triple -> SIP sample.

A `Controller` serves all the episodes that are running side by side (vector environments). At each control
step it asks its label source for one label per episode (one batched `classifier.predict` call for all of
them), turns labels into triples through the mapping (with the confidence fallback and the smoothing of
policy/runtime/smoothing.py), groups the episodes by triple and makes one batched sampler call per group
(policy/runtime/grouping.py). Every decision is one `Decision` record: label (after fallback and smoothing), the
raw label and its confidence, whether the fallback or the escalation fired, the oracle phase, the triple, its NFE,
and the episode's share of the frame-render, classifier and policy wall time. The episode's log keeps them as one
list per field (LOG_KEYS), the form the rollout results store.

The execution horizon: a triple may carry its own actions per call (`5:euler:ode:euler@15`); a call made under
it executes that many actions of its chunk (fewer if the episode ends), a triple without one the policy's
n_action_steps. The label source is consulted at every policy call and only there: a chunk started under one
label runs to its end even if the scene has changed meanwhile, so a label's horizon is a promise that its
states tolerate that many open-loop actions (a longer horizon saves calls, a shorter one reacts sooner).

Escalation (`escalate`, label -> n): an episode whose label stays L for more than n control steps in a row gets
`escalate_triple` (default: the max triple) until its label changes. Why: a label that overstays contradicts
what it means or says the policy is stuck. On Push-T, End during a running episode is such a label (the
oracle's End is the coverage that ends the episode): the CNN says it when the T is almost in place, where a
cheap ODE triple can stall just short of the goal coverage and a costlier or stochastic triple gets it over.

Label sources: `ClassifierSource` (any object with `classes` and `predict`), `OracleSource` (the privileged
phase from the simulator, policy.envs.oracle.phase), `RandomSource` (labels drawn from a histogram with the
episode's own generator) and none (a fixed triple every step).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from policy.runtime.config import check_escalate, parse_escalate
from policy.runtime.errors import RuntimeConfigError
from policy.runtime.grouping import episode_generator, group_by_triple, sample_group
from policy.runtime.modes import max_triple_of
from policy.runtime.protocol import Classifier
from policy.runtime.smoothing import LabelSmoother
from policy.triple import Triple


@dataclass
class SourceOutput:
    probs: np.ndarray | None  # (B, C) for a classifier, else None
    labels: list[str]  # the top label of each row
    frame_s: list[float]  # per episode: time to render its frame
    classifier_s: float  # the whole batched predict call


class ClassifierSource:
    """Frames rendered at `frame_size` (or the observation image when it has that size) -> classifier."""

    kind = "classifier"

    def __init__(self, classifier: Classifier, frame_size: int = 96) -> None:
        if not isinstance(classifier, Classifier):
            raise RuntimeConfigError("classifier: needs 'classes' and 'predict(images)'")
        self.classifier = classifier
        self.classes = list(classifier.classes)
        self.frame_size = int(frame_size)

    def frame(self, env: Any, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        img = obs.get("image")
        if img is not None and img.shape[0] == self.frame_size and img.shape[1] == self.frame_size:
            return img
        return env.render(self.frame_size)

    def __call__(self, episodes: Sequence[EpisodeState]) -> SourceOutput:
        frames, frame_s = [], []
        for ep in episodes:
            t0 = time.perf_counter()
            frames.append(self.frame(ep.env, ep.obs))
            frame_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        probs = np.asarray(self.classifier.predict(np.stack(frames)), dtype=np.float64)
        classifier_s = time.perf_counter() - t0
        if probs.shape != (len(frames), len(self.classes)) or not np.isfinite(probs).all():
            raise RuntimeConfigError(f"classifier: predict returned shape {probs.shape} (or non-finite values), "
                                     f"expected ({len(frames)}, {len(self.classes)})")
        labels = [self.classes[i] for i in probs.argmax(axis=1)]
        return SourceOutput(probs, labels, frame_s, classifier_s)


class OracleSource:
    """The privileged phase of the current simulator state (never seen by a classifier)."""

    kind = "oracle"

    def __call__(self, episodes: Sequence[EpisodeState]) -> SourceOutput:
        labels = []
        for ep in episodes:
            if ep.current_phase is None:
                ep.current_phase = ep.phase()
            if ep.current_phase is None:
                raise RuntimeConfigError(f"oracle mode: task {ep.env.name!r} has no oracle phase")
            labels.append(ep.current_phase)
        return SourceOutput(None, labels, [0.0] * len(episodes), 0.0)


class RandomSource:
    """Labels drawn independently at every control step from a label histogram (the episode's own rng)."""

    kind = "random"

    def __init__(self, histogram: Mapping[str, float]) -> None:
        items = [(str(k), float(v)) for k, v in histogram.items() if float(v) > 0]
        if not items:
            raise RuntimeConfigError("random mode: the label histogram is empty (did the reference mode run?)")
        self.labels = [k for k, _ in items]
        weights = np.asarray([v for _, v in items])
        self.p = weights / weights.sum()

    def __call__(self, episodes: Sequence[EpisodeState]) -> SourceOutput:
        labels = [self.labels[int(ep.rng.choice(len(self.labels), p=self.p))] for ep in episodes]
        return SourceOutput(None, labels, [0.0] * len(episodes), 0.0)


LOG_KEYS = ("t", "label", "raw_label", "confidence", "fallback", "escalated", "phase", "triple", "nfe", "actions",
            "batch", "frame_s", "classifier_s", "policy_s", "sim_s")


@dataclass
class Decision:
    """One episode's decision at one control step and what it cost: one row of its log (see LOG_KEYS)."""

    t: int  # the environment step the chunk starts at
    triple: Triple
    label: str | None = None  # after fallback and smoothing; None without a label source
    raw_label: str | None = None  # the source's top label
    confidence: float | None = None  # the classifier's top probability
    fallback: bool = False  # the confidence fallback chose the second label
    escalated: bool = False  # the label overstayed: the escalation triple
    phase: str | None = None  # the oracle phase, when recorded
    nfe: int = 0
    actions: int = 0  # actions the call returned to execute (its horizon; the episode may end sooner)
    batch: int = 0  # episodes in the sampler call
    frame_s: float = 0.0
    classifier_s: float = 0.0  # share of the batched classifier call
    policy_s: float = 0.0  # share of the batched sampler call

    def log_row(self) -> dict[str, Any]:
        """The row as the episode log stores it; sim_s is filled in by the rollout loop after the chunk ran."""
        return {"t": self.t, "label": self.label, "raw_label": self.raw_label,
                "confidence": None if self.confidence is None else round(self.confidence, 4),
                "fallback": self.fallback, "escalated": self.escalated, "phase": self.phase,
                "triple": str(self.triple), "nfe": self.nfe, "actions": self.actions, "batch": self.batch, "frame_s": self.frame_s,
                "classifier_s": self.classifier_s, "policy_s": self.policy_s, "sim_s": 0.0}


@dataclass
class EpisodeState:
    """One running episode: its environment, observation history, generator and decision log."""

    env: Any
    seed: int
    sample_seed: int
    keys: list[str]
    n_obs_steps: int
    obs: dict[str, np.ndarray]
    smoother: LabelSmoother | None
    record_phase: bool = True
    generator: torch.Generator = field(init=False)
    rng: np.random.Generator = field(init=False)
    history: dict[str, list[np.ndarray]] = field(default_factory=dict)
    log: dict[str, list[Any]] = field(default_factory=lambda: {k: [] for k in LOG_KEYS})
    done: bool = False
    current_phase: str | None = None  # the oracle phase at this control step (None until asked)
    run_label: str | None = None  # the label of the current run of equal labels, and its length
    run_len: int = 0

    def __post_init__(self) -> None:
        self.generator = episode_generator(self.sample_seed, self.seed)
        # random labels get their own stream so they never shift the sampler's noise
        self.rng = np.random.default_rng([int(self.sample_seed), int(self.seed), 1])
        for k in self.keys:
            self.history[k] = [self.obs[k]] * self.n_obs_steps
        if self.smoother is not None:
            self.smoother.reset()

    def record(self, decision: Decision) -> None:
        for key, value in decision.log_row().items():
            self.log[key].append(value)

    def push(self, obs: dict[str, np.ndarray]) -> None:
        self.obs = obs
        for k in self.keys:
            self.history[k] = [*self.history[k][1:], obs[k]]

    def phase(self) -> str | None:
        from policy.envs.oracle import phase

        try:
            return phase(self.env.name, self.env.privileged())
        except Exception:  # tasks without an oracle (synthetic test tasks): no phase
            return None


class Controller:
    """Decides a triple per running episode and samples their action chunks, grouped by triple."""

    def __init__(self, policy: Any, *, source: Any = None, mapping: Mapping[str, Triple] | None = None,
                 fixed: Triple | None = None, max_triple: Triple | None = None,
                 confidence_threshold: float | None = None, smoothing: str = "none", hold: int = 2,
                 hold_up: int | None = None, batched: bool = True, record_phase: bool = True,
                 escalate: Mapping[str, int] | None = None, escalate_triple: Triple | None = None) -> None:
        if (fixed is None) == (source is None):
            raise RuntimeConfigError("a controller needs exactly one of a label source or a fixed triple")
        if source is not None and not mapping:
            raise RuntimeConfigError("a label source needs a mapping label -> triple")
        if confidence_threshold is not None and not 0.0 <= float(confidence_threshold) <= 1.0:
            raise RuntimeConfigError(f"confidence_threshold: must lie in [0, 1], got {confidence_threshold!r}")
        self.policy = policy
        self.source = source
        self.mapping = dict(mapping or {})
        self.fixed = fixed
        self.max_triple = max_triple or (max_triple_of(self.mapping) if self.mapping else fixed)
        self.threshold = None if confidence_threshold is None else float(confidence_threshold)
        self.smoothing = smoothing
        self.hold, self.hold_up = hold, hold_up
        self.batched = batched
        self.record_phase = record_phase
        self.escalate = parse_escalate(escalate) if source is not None else {}
        check_escalate(self.escalate, list(self.mapping))
        self.escalate_triple = escalate_triple or self.max_triple
        cfg = policy.config
        self.default_actions = int(cfg.n_action_steps)
        self._check_horizons(cfg)
        self.keys = (["state"] if cfg.obs_type == "state" or cfg.use_state_with_image else []) + (
            ["image"] if cfg.obs_type == "image" else [])
        # check the smoothing options once, before any episode runs
        self._make_smoother()

    def _check_horizons(self, cfg: Any) -> None:
        """Every triple this controller can use executes at most what the policy's chunk holds."""
        most = int(cfg.horizon) - int(cfg.n_obs_steps) + 1
        named = [(f"mapping entry {k!r}", t) for k, t in self.mapping.items()]
        named += [("fixed triple", self.fixed), ("max triple", self.max_triple), ("escalate triple",
                                                                                self.escalate_triple)]
        for where, t in named:
            if t is not None and t.action_steps > most:
                raise RuntimeConfigError(f"{where}: {t} executes {t.action_steps} actions per call; this checkpoint "
                                         f"executes at most {most} (horizon {cfg.horizon}, {cfg.n_obs_steps} "
                                         "observed steps)")

    def _make_smoother(self) -> LabelSmoother | None:
        if self.source is None or getattr(self.source, "kind", "") != "classifier":
            return None  # oracle and random labels are used as they come
        cost = {k: t.nfe for k, t in self.mapping.items()}
        return LabelSmoother(self.smoothing, self.hold, cost, self.hold_up)

    def start(self, env: Any, seed: int, sample_seed: int) -> EpisodeState:
        obs = env.reset(seed)
        return EpisodeState(env, int(seed), int(sample_seed), self.keys, self.policy.config.n_obs_steps, obs,
                            self._make_smoother(), self.record_phase)

    def _label(self, ep: EpisodeState, raw: str, probs: np.ndarray | None, classes: list[str] | None,
               ) -> tuple[str, float | None, bool]:
        confidence, fallback, label = None, False, raw
        if probs is not None and classes is not None:
            order = np.argsort(-probs, kind="stable")
            confidence = float(probs[order[0]])
            if self.threshold is not None and confidence < self.threshold and len(order) > 1:
                second = classes[order[1]]
                t1, t2 = self.mapping.get(raw), self.mapping.get(second)
                if t2 is not None and (t1 is None or t2.nfe > t1.nfe):
                    label, fallback = second, True
        if ep.smoother is not None:
            label = ep.smoother(label)
        return label, confidence, fallback

    def step(self, episodes: Sequence[EpisodeState]) -> list[np.ndarray]:
        """Decide, sample and log one control step for every given (running) episode -> action chunks."""
        for ep in episodes:
            ep.current_phase = ep.phase() if self.record_phase else None
        decisions = self._decide(episodes)
        actions = self._sample(episodes, decisions)
        for ep, decision in zip(episodes, decisions, strict=True):
            ep.record(decision)
        return actions

    def _decide(self, episodes: Sequence[EpisodeState]) -> list[Decision]:
        """One decision per episode: the fixed triple, or the label source's label (after fallback and
        smoothing) mapped to its triple, escalated when the label overstays."""
        if self.source is None:
            return [Decision(int(ep.env.t), self.fixed, phase=ep.current_phase) for ep in episodes]
        out = self.source(episodes)
        classes = getattr(self.source, "classes", None)
        share = out.classifier_s / len(episodes)  # one batched call: each episode's share
        decisions = []
        for i, ep in enumerate(episodes):
            raw = out.labels[i]
            label, conf, fell = self._label(ep, raw, None if out.probs is None else out.probs[i], classes)
            escalated = self._overstays(ep, label)
            # an unmapped letter spends the max triple
            triple = self.escalate_triple if escalated else self.mapping.get(label, self.max_triple)
            decisions.append(Decision(int(ep.env.t), triple, label=label, raw_label=raw, confidence=conf,
                                      fallback=fell, escalated=escalated, phase=ep.current_phase,
                                      frame_s=out.frame_s[i], classifier_s=share))
        return decisions

    def _overstays(self, ep: EpisodeState, label: str) -> bool:
        """Count the episode's run of equal labels; True once it is longer than the label's escalate limit."""
        if label == ep.run_label:
            ep.run_len += 1
        else:
            ep.run_label, ep.run_len = label, 1
        limit = self.escalate.get(label)
        return limit is not None and ep.run_len > limit

    def _sample(self, episodes: Sequence[EpisodeState], decisions: list[Decision]) -> list[np.ndarray]:
        """One batched sampler call per triple (or per episode when not batched) -> each episode's action chunk;
        each decision gets its NFE, batch size and share of the call's wall time."""
        n = len(episodes)
        triples = [d.triple for d in decisions]
        obs = self._obs_batch(episodes)
        actions: list[np.ndarray | None] = [None] * n
        groups = list(group_by_triple(triples).values()) if self.batched else [[i] for i in range(n)]
        for rows in groups:
            # one call for rows that differ only in horizon: the longest is sampled, each keeps its prefix
            wants = [triples[i].actions_for(self.default_actions) for i in rows]
            res = sample_group(self.policy, _take(obs, rows), triples[rows[0]].sampler,
                               [episodes[i].generator for i in rows], action_steps=max(wants))
            for j, i in enumerate(rows):
                actions[i] = res.actions[j][: wants[j]]
                d = decisions[i]
                d.policy_s, d.batch, d.nfe, d.actions = res.wall_s / len(rows), len(rows), res.nfe, wants[j]
        return [a for a in actions if a is not None]

    def _obs_batch(self, episodes: Sequence[EpisodeState]) -> dict[str, np.ndarray]:
        return {k: np.stack([np.stack(ep.history[k]) for ep in episodes]) for k in self.keys}


def _take(obs: dict[str, np.ndarray], rows: list[int]) -> dict[str, np.ndarray]:
    return {k: v[rows] for k, v in obs.items()}
