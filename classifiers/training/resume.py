"""Resume state of a training run: per-epoch fit checkpoints, the finished study rows and the random generators.

A run keeps, in its ``checkpoint_dir``: ``train_state.pt`` (the main fit), ``train_state_n{N}.pt`` (the data-
efficiency fit on N images) and ``studies.json`` (study rows already measured). Each carries the run's
fingerprint; a state of another run is refused, never mixed in. Files are replaced atomically, so a run killed
mid-write resumes from the previous epoch.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from classifiers.atomic import atomic_path, write_text_atomic
from classifiers.params import TrainingError

CHECKPOINT = "train_state.pt"
STUDIES = "studies.json"


def study_checkpoint(ckdir: Path | None, n: int) -> Path | None:
    return ckdir / f"train_state_n{n}.pt" if ckdir else None


def member_checkpoint(ckdir: Path | None, i: int) -> Path | None:
    """Where committee member i keeps its resume state."""
    return ckdir / f"train_state_member{i}.pt" if ckdir else None


def remove_checkpoints(checkpoint_dir: str | os.PathLike[str]) -> None:
    """Forget a run's resume state (for a job that is restarted from scratch, and once a run is complete)."""
    ck = Path(checkpoint_dir)
    if ck.is_dir():
        for f in [ck / CHECKPOINT, ck / STUDIES, *ck.glob("train_state_n*.pt"), *ck.glob("train_state_member*.pt")]:
            f.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------------------
# random generators


def rng_state(device: torch.device) -> dict[str, Any]:
    state = {"cpu": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: Mapping[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["cpu"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


@contextlib.contextmanager
def own_rng(seed: int, device: torch.device) -> Iterator[None]:
    # the caller's global RNG is left as it was: training draws from a forked, seeded one
    devices = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        yield


# ---------------------------------------------------------------------------------------------
# fit checkpoints


def save_fit_state(ckpt: Path, fingerprint: str, model: nn.Module, opt: torch.optim.Optimizer,
                   device: torch.device, state: Mapping[str, Any]) -> None:
    """Weights, optimizer, random generators and the loop state after an epoch."""
    with atomic_path(ckpt) as tmp:
        torch.save({"fingerprint": fingerprint, "model": model.state_dict(),
                    "optimizer": opt.state_dict(), "rng": rng_state(device), **state}, str(tmp))


def load_fit_state(ckpt: Path, fingerprint: str) -> dict[str, Any] | None:
    """The saved state of this run's fit at ``ckpt``, None when there is none."""
    if not ckpt.is_file():
        return None
    try:
        saved = torch.load(str(ckpt), map_location="cpu", weights_only=True)
    except Exception as exc:
        raise TrainingError(f"{ckpt}: checkpoint cannot be read ({exc}); delete it to start over") from None
    if saved.get("fingerprint") != fingerprint:
        raise TrainingError(f"{ckpt}: checkpoint belongs to a different training run; delete it to start over")
    return saved


# ---------------------------------------------------------------------------------------------
# study rows


def load_study_rows(ckdir: Path | None, fingerprint: str) -> dict[str, Any]:
    """Data-efficiency rows this run measured already (by training size), {} for a fresh run."""
    store = ckdir / STUDIES if ckdir else None
    if store is not None and store.is_file():
        saved = json.loads(store.read_text())
        if saved.get("fingerprint") == fingerprint:
            return saved.get("rows", {})
    return {}


def save_study_rows(ckdir: Path | None, fingerprint: str, rows: Mapping[str, Any]) -> None:
    if ckdir is not None:
        write_text_atomic(ckdir / STUDIES, json.dumps({"fingerprint": fingerprint, "rows": rows}))
