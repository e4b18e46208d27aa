"""Train a stochastic interpolant policy on episode stores (Diffusion Policy's recipe).

AdamW (lr 1e-4, weight decay 1e-6, betas 0.95/0.999), cosine schedule with 500 linear warm-up steps, gradient
clipping at 1.0, EMA of the weights (power 0.75, max 0.9999), batch 256. Checkpoints every N epochs go to the
checkpoint folder (by default the output folder itself): a complete policy folder (config.json,
model.safetensors with the EMA weights, normalizer.json, loss.png) plus train_state.pt, which holds
everything needed to continue bit-for-bit: raw weights, EMA, optimiser, scheduler, every random generator,
the epoch, the shuffled order and the position inside it.

All randomness comes from explicit torch generators seeded from `seed` (initial weights, shuffling, and the
noise/time/crop draws), so a run interrupted and resumed produces the same weights as an uninterrupted one.

Hooks for background jobs: `progress(fraction, message)`, `should_stop()` (checked before every step: the
state is saved, then TrainingCancelled is raised), `checkpoint_dir` (where resumable state lives).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policy.configuration_sip import SIPConfig
from policy.dataset import DatasetError, WindowDataset
from policy.modeling_sip import SIPPolicy
from policy.normalize import Normalizer
from policy.run_config import TrainConfig, TrainingError

TRAIN_STATE_NAME = "train_state.pt"
LOSS_PNG_NAME = "loss.png"

Progress = Callable[[float, str], None]


class TrainingCancelled(RuntimeError):
    """should_stop() returned True; the resumable state was saved to the checkpoint folder."""


@dataclass
class TrainResult:
    out: Path
    epochs: int
    steps: int
    final_loss: float
    elapsed_s: float
    n_windows: int
    n_episodes: int
    n_parameters: int
    losses: list[float]


class EMA:
    """Exponential moving average of a model's weights with Diffusion Policy's warm-up of the decay.

    decay(step) = min(max_value, 1 - (1 + step) ** -power): small at first so the average tracks the fast
    early changes, approaching max_value later.
    """

    def __init__(self, model: torch.nn.Module, power: float = 0.75, max_value: float = 0.9999) -> None:
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.power, self.max_value = power, max_value
        self.step = 0

    def decay(self) -> float:
        step = self.step - 1
        if step <= 0:
            return 0.0
        return float(min(self.max_value, max(0.0, 1.0 - (1.0 + step) ** -self.power)))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.step += 1
        d = self.decay()
        for ema_p, p in zip(self.model.parameters(), model.parameters(), strict=True):
            ema_p.mul_(d).add_(p.detach(), alpha=1.0 - d)
        for ema_b, b in zip(self.model.buffers(), model.buffers(), strict=True):
            ema_b.copy_(b)

    def state_dict(self) -> dict[str, Any]:
        return {"model": self.model.state_dict(), "step": self.step}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.step = int(state["step"])


def cosine_with_warmup(warmup: int, total: int) -> Callable[[int], float]:
    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / max(warmup, 1)
        progress = (step - warmup) / max(total - warmup, 1)
        return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

    return factor


def _plot_losses(losses: Sequence[float], steps_per_epoch: int, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    y = np.asarray(losses, dtype=np.float64)
    if len(y):
        ax.plot(np.arange(len(y)), y, lw=0.5, alpha=0.35, label="step")
        k = max(1, min(len(y) // 20, steps_per_epoch * 5))
        if len(y) >= k > 1:
            smooth = np.convolve(y, np.ones(k) / k, mode="valid")
            ax.plot(np.arange(k - 1, len(y)), smooth, lw=1.5, label=f"mean of {k}")
        ax.set_yscale("log")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("loss")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


def load_train_state(directory: str | Path) -> dict[str, Any] | None:
    path = Path(directory) / TRAIN_STATE_NAME
    if not path.is_file():
        return None
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise TrainingError(f"{path}: unreadable resume state ({exc})") from None


def _load_init(directory: str | Path) -> dict[str, Any]:
    """Config, normaliser, raw and EMA weights of a checkpoint (raw = EMA when it has no train_state.pt)."""
    from policy.modeling_sip import CheckpointError

    try:
        ema_policy = SIPPolicy.from_pretrained(directory)
    except CheckpointError as exc:
        raise TrainingError(f"init_from: {exc}") from None
    ema = ema_policy.state_dict()
    saved = load_train_state(directory)
    raw = saved["model"] if saved is not None else ema
    return {"config": ema_policy.config, "normalizer": ema_policy.normalizer, "model": raw, "ema": ema}


def train(
    data: str | Path | Sequence[str | Path],
    out: str | Path,
    config: TrainConfig | None = None,
    *,
    progress: Progress | None = None,
    should_stop: Callable[[], bool] | None = None,
    checkpoint_dir: str | Path | None = None,
    resume: bool = False,
    init_from: str | Path | None = None,
    dataset: WindowDataset | None = None,
) -> TrainResult:
    """Train (or continue training) a policy; the final checkpoint lands in `out`.

    With `resume`, training continues from `checkpoint_dir/train_state.pt` (default: `out`) if it exists;
    `config.epochs` may be larger than the saved run's (train further) but the other settings are the saved
    ones. Without `resume`, an existing train_state.pt in the checkpoint folder is an error (never silently
    overwritten). `init_from`: start a new run (fresh optimiser, warm-up and schedule) from another
    checkpoint's weights, network config and normaliser, e.g. a DAgger round on the enlarged data.
    """
    config = TrainConfig.parse(config) if config is not None else TrainConfig()
    out = Path(out)
    ckpt_dir = Path(checkpoint_dir) if checkpoint_dir is not None else out
    saved = load_train_state(ckpt_dir) if resume else None
    if not resume and (ckpt_dir / TRAIN_STATE_NAME).exists():
        raise TrainingError(f"{ckpt_dir}: holds a training run already (resume it, or choose another folder)")
    if saved is not None:
        config = TrainConfig.parse({**saved["train_config"], "epochs": max(config.epochs,
                                                                           saved["train_config"]["epochs"])})

    init = _load_init(init_from) if saved is None and init_from is not None else None
    if saved is not None:
        horizons = saved["policy_config"]
    elif init is not None:
        horizons = init["config"].to_dict()
        config = config.model_copy(update={"obs_type": init["config"].obs_type})
    else:
        horizons = config.network()
    ds = dataset or WindowDataset(data, obs_type=config.obs_type,
                                  n_obs_steps=horizons.get("n_obs_steps", 2),
                                  horizon=horizons.get("horizon", 16),
                                  n_action_steps=horizons.get("n_action_steps", 8))
    if len(ds) < 1:
        raise DatasetError("no training windows")

    if saved is not None:
        policy_cfg = SIPConfig.from_dict(saved["policy_config"], source=f"{ckpt_dir / TRAIN_STATE_NAME}")
        normalizer = Normalizer.from_dict(saved["normalizer"])
        if policy_cfg.state_dim != ds.state_dim or policy_cfg.action_dim != ds.action_dim:
            raise TrainingError(f"{ckpt_dir}: saved policy has state/action dims {policy_cfg.state_dim}/"
                                f"{policy_cfg.action_dim}, the data has {ds.state_dim}/{ds.action_dim}")
    elif init is not None:
        policy_cfg, normalizer = init["config"], init["normalizer"]
        if policy_cfg.state_dim != ds.state_dim or policy_cfg.action_dim != ds.action_dim:
            raise TrainingError(f"{init_from}: policy has state/action dims {policy_cfg.state_dim}/"
                                f"{policy_cfg.action_dim}, the data has {ds.state_dim}/{ds.action_dim}")
    else:
        task = str(getattr(ds.sources[0].store, "attrs", {}).get("env", "unknown"))
        fields = {"task": task, "obs_type": config.obs_type, "state_dim": ds.state_dim,
                  "action_dim": ds.action_dim, "interpolant": config.interpolant, "target": config.target,
                  **config.network()}
        policy_cfg = SIPConfig.from_dict(fields, source="training options")
        normalizer = ds.fit_normalizer()

    torch.manual_seed(config.seed)  # initial weights (overwritten on resume)
    model = SIPPolicy(policy_cfg, normalizer)
    model.train()
    ema = EMA(model, config.ema_power, config.ema_max)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, betas=config.betas,
                                  weight_decay=config.weight_decay)
    steps_per_epoch = math.ceil(len(ds) / config.batch_size)
    total_steps = steps_per_epoch * config.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, cosine_with_warmup(config.warmup_steps, total_steps))
    g_shuffle = torch.Generator().manual_seed(config.seed + 1)
    g_noise = torch.Generator().manual_seed(config.seed + 2)
    epoch, batch_pos, step, perm = 0, 0, 0, None
    losses: list[float] = []
    elapsed_before = 0.0
    if saved is not None:
        model.load_state_dict(saved["model"])
        ema.load_state_dict(saved["ema"])
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        g_shuffle.set_state(saved["g_shuffle"])
        g_noise.set_state(saved["g_noise"])
        epoch, batch_pos, step = int(saved["epoch"]), int(saved["batch_pos"]), int(saved["step"])
        perm = saved["perm"]
        losses = [float(x) for x in saved["losses"].tolist()]
        elapsed_before = float(saved.get("elapsed_s", 0.0))
        if perm is not None and len(perm) != len(ds):
            raise TrainingError(f"{ckpt_dir}: saved run had {len(perm)} windows per epoch, the data has {len(ds)}")
    elif init is not None:
        model.load_state_dict(init["model"])
        ema.model.load_state_dict(init["ema"])
    # The schedule's length follows the (possibly extended) epoch count.
    scheduler.lr_lambdas[0] = cosine_with_warmup(config.warmup_steps, total_steps)

    t0 = time.monotonic()
    title = f"{policy_cfg.task} {policy_cfg.obs_type} {policy_cfg.interpolant}/{policy_cfg.target}"

    def elapsed() -> float:
        return elapsed_before + time.monotonic() - t0

    def save(directory: Path, with_state: bool) -> None:
        extra: dict[str, Any] = {LOSS_PNG_NAME: lambda p: _plot_losses(losses, steps_per_epoch, p, title)}
        if with_state:
            state = {
                "model": model.state_dict(), "ema": ema.state_dict(), "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(), "g_shuffle": g_shuffle.get_state(),
                "g_noise": g_noise.get_state(), "epoch": epoch, "batch_pos": batch_pos, "step": step,
                "perm": perm, "losses": torch.tensor(losses, dtype=torch.float64),
                "train_config": config.to_dict(), "policy_config": policy_cfg.to_dict(),
                "normalizer": normalizer.to_dict(), "elapsed_s": elapsed(),
            }
            extra[TRAIN_STATE_NAME] = lambda p: torch.save(state, p)
        ema.model.normalizer = normalizer
        ema.model.save_pretrained(directory, extra_files=extra)

    def report(msg: str) -> None:
        if progress is not None:
            progress(min(step / max(total_steps, 1), 1.0), msg)

    report(f"{len(ds)} windows from {ds.n_episodes} episodes, {model.num_parameters():,} parameters")
    while epoch < config.epochs:
        if perm is None:
            perm = torch.randperm(len(ds), generator=g_shuffle)
        while batch_pos < steps_per_epoch:
            if should_stop is not None and should_stop():
                save(ckpt_dir, with_state=True)
                raise TrainingCancelled(f"stopped at epoch {epoch}, step {step}; resumable state in {ckpt_dir}")
            idx = perm[batch_pos * config.batch_size : (batch_pos + 1) * config.batch_size]
            batch = ds.batch(idx.numpy(), normalizer)
            loss = model.compute_loss(batch, generator=g_noise)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            scheduler.step()
            ema.update(model)
            losses.append(float(loss.detach()))
            step += 1
            batch_pos += 1
            if step % 10 == 0 or batch_pos == steps_per_epoch:
                report(f"epoch {epoch + 1}/{config.epochs} loss {np.mean(losses[-steps_per_epoch:]):.4f}")
        epoch += 1
        batch_pos, perm = 0, None
        if epoch % config.checkpoint_every == 0 and epoch < config.epochs:
            save(ckpt_dir, with_state=True)
    save(ckpt_dir, with_state=True)
    if ckpt_dir.resolve() != out.resolve():
        save(out, with_state=False)
    report("done")
    return TrainResult(out=out, epochs=epoch, steps=step, final_loss=float(np.mean(losses[-steps_per_epoch:])),
                       elapsed_s=elapsed(), n_windows=len(ds), n_episodes=ds.n_episodes,
                       n_parameters=model.num_parameters(), losses=losses)
