"""Training windows from episode stores: n_obs_steps observations and `horizon` actions per sample.

Window layout (Diffusion Policy's SequenceSampler): a window starting at step s covers steps s .. s+horizon-1;
observations are its first n_obs_steps steps, actions all of them, so the action chunk starts at the first
observed step. Starts run from -(n_obs_steps - 1) to length - horizon + (n_action_steps - 1): every step of an
episode is the "current" step of some window, and steps outside the episode repeat its first/last step (edge
padding, the same rule as `EpisodeStore.window`).

Low-dim arrays are read into memory once; images are read per window through the store.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policy.normalize import Normalizer


class DatasetError(ValueError):
    """Training data that cannot be used (names the dataset and the problem)."""


@dataclass(frozen=True)
class _Source:
    store: Any
    path: str
    ep_starts: np.ndarray  # global start offset of each episode in the concatenated arrays
    ep_lengths: np.ndarray
    local_starts: np.ndarray  # start of each episode inside this store's arrays


def _open_store(path: str | Path) -> Any:
    from policy.episodes import EpisodeStore

    try:
        return EpisodeStore.open(path)
    except Exception as exc:  # the store raises EpisodeFormatError; any failure here is bad input
        raise DatasetError(f"{path}: cannot open as an episode store ({exc})") from None


class WindowDataset:
    """All windows of one or more episode stores, with normalised batches on demand."""

    def __init__(self, paths: str | Path | Sequence[str | Path], n_obs_steps: int = 2, horizon: int = 16,
                 n_action_steps: int = 8, obs_type: str = "state", stores: Sequence[Any] | None = None) -> None:
        if isinstance(paths, (str, Path)):
            paths = [paths]
        paths = [str(p) for p in paths]
        stores = list(stores) if stores is not None else [_open_store(p) for p in paths]
        if not stores:
            raise DatasetError("no training data given")
        self.n_obs_steps, self.horizon, self.n_action_steps = n_obs_steps, horizon, n_action_steps
        self.obs_type = obs_type
        states, actions, sources = [], [], []
        offset = 0
        for path, store in zip(paths, stores, strict=True):
            keys = set(store.keys)
            need = {"state", "action"} | ({"img"} if obs_type == "image" else set())
            missing = sorted(need - keys)
            if missing:
                raise DatasetError(f"{path}: episode store has no {', '.join('data/' + m for m in missing)}")
            if store.n_episodes == 0:
                raise DatasetError(f"{path}: episode store has no episodes")
            s = np.asarray(store.array("state")[:], dtype=np.float32)
            a = np.asarray(store.array("action")[:], dtype=np.float32)
            if s.ndim != 2 or a.ndim != 2 or len(s) != len(a):
                raise DatasetError(f"{path}: data/state {s.shape} and data/action {a.shape} must be (T, D) of one T")
            if states and (s.shape[1] != states[0].shape[1] or a.shape[1] != actions[0].shape[1]):
                raise DatasetError(f"{path}: state/action dims {s.shape[1]}/{a.shape[1]} differ from "
                                   f"{paths[0]} ({states[0].shape[1]}/{actions[0].shape[1]})")
            if not (np.isfinite(s).all() and np.isfinite(a).all()):
                raise DatasetError(f"{path}: data/state or data/action contains NaN or infinity")
            local = np.array([store.episode_slice(i).start for i in range(store.n_episodes)], dtype=np.int64)
            lengths = np.array([store.episode_slice(i).stop - store.episode_slice(i).start
                                for i in range(store.n_episodes)], dtype=np.int64)
            if (lengths < 1).any():
                raise DatasetError(f"{path}: an episode has no steps")
            sources.append(_Source(store, path, local + offset, lengths, local))
            states.append(s)
            actions.append(a)
            offset += len(s)
        self.state = np.concatenate(states)
        self.action = np.concatenate(actions)
        self.sources = sources
        self.state_dim, self.action_dim = self.state.shape[1], self.action.shape[1]
        # One row per window: (source, episode, start relative to the episode).
        rows = []
        lo = -(n_obs_steps - 1)
        for si, src in enumerate(sources):
            for ei, length in enumerate(src.ep_lengths):
                hi = int(length) - horizon + (n_action_steps - 1)
                starts = np.arange(lo, max(hi, lo) + 1)
                rows.append(np.stack([np.full_like(starts, si), np.full_like(starts, ei), starts], axis=1))
        self.windows = np.concatenate(rows).astype(np.int64)
        # Per window: its episode's global start and length (vectorised batch assembly).
        starts_by_src = [src.ep_starts for src in sources]
        lengths_by_src = [src.ep_lengths for src in sources]
        self._win_ep_start = np.array([starts_by_src[s][e] for s, e in self.windows[:, :2]], dtype=np.int64)
        self._win_ep_len = np.array([lengths_by_src[s][e] for s, e in self.windows[:, :2]], dtype=np.int64)
        self.normalizer: Normalizer | None = None

    def __len__(self) -> int:
        return len(self.windows)

    @property
    def n_episodes(self) -> int:
        return sum(len(s.ep_lengths) for s in self.sources)

    def fit_normalizer(self) -> Normalizer:
        return Normalizer.fit({"state": self.state, "action": self.action})

    def _step_indices(self, index: np.ndarray, length: int) -> np.ndarray:
        """Global array indices (N, length) of windows `index`' steps, edge-padded inside their episodes."""
        ep_start, ep_len = self._win_ep_start[index], self._win_ep_len[index]
        rel = self.windows[index, 2][:, None] + np.arange(length)[None, :]
        rel = np.clip(rel, 0, ep_len[:, None] - 1)
        return ep_start[:, None] + rel

    def batch(self, index: np.ndarray | torch.Tensor, normalizer: Normalizer | None = None) -> dict[str, torch.Tensor]:
        """Windows `index` -> {"state": (B, To, S), "action": (B, H, A)} normalised, plus "image" (B, To, H, W, 3)."""
        norm = normalizer or self.normalizer
        if norm is None:
            raise DatasetError("no normaliser: call fit_normalizer() or pass one")
        index = np.asarray(index, dtype=np.int64)
        rows = self.windows[index]
        idx = self._step_indices(index, self.horizon)
        state = norm["state"].normalize(self.state[idx[:, : self.n_obs_steps]])
        action = norm["action"].normalize(self.action[idx])
        out = {"state": torch.from_numpy(np.ascontiguousarray(state, dtype=np.float32)),
               "action": torch.from_numpy(np.ascontiguousarray(action, dtype=np.float32))}
        if self.obs_type == "image":
            frames = []
            for s, e, st in rows:
                src = self.sources[int(s)]
                frames.append(np.asarray(src.store.window("img", int(e), int(st), self.n_obs_steps)))
            out["image"] = torch.from_numpy(np.stack(frames))
        return out
