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
    saved, config = _saved_run(ckpt_dir, config, resume)
    init = _load_init(init_from) if saved is None and init_from is not None else None
    horizons, config = _horizons(config, saved, init)
    ds = dataset or WindowDataset(data, obs_type=config.obs_type,
                                  n_obs_steps=horizons.get("n_obs_steps", 2),
                                  horizon=horizons.get("horizon", 16),
                                  n_action_steps=horizons.get("n_action_steps", 8))
    if len(ds) < 1:
        raise DatasetError("no training windows")
    policy_cfg, normalizer = _policy_setup(ds, config, saved, init, ckpt_dir, init_from)
    run = _Run(config, policy_cfg, normalizer, ds, progress)
    run.restore(saved, init, ckpt_dir)
    run.report(f"{len(ds)} windows from {ds.n_episodes} episodes, {run.model.num_parameters():,} parameters")
    while run.epoch < config.epochs:
        run.fit_epoch(should_stop, ckpt_dir)
        if run.epoch % config.checkpoint_every == 0 and run.epoch < config.epochs:
            run.save(ckpt_dir, with_state=True)
    run.save(ckpt_dir, with_state=True)
    if ckpt_dir.resolve() != out.resolve():
        run.save(out, with_state=False)
    run.report("done")
    return run.result(out)


def _saved_run(ckpt_dir: Path, config: TrainConfig, resume: bool) -> tuple[dict[str, Any] | None, TrainConfig]:
    """The resume state (with `resume`) and the config to train with: the saved run's, with the larger of the two
    epoch counts. Without `resume` an existing state is refused."""
    saved = load_train_state(ckpt_dir) if resume else None
    if not resume and (ckpt_dir / TRAIN_STATE_NAME).exists():
        raise TrainingError(f"{ckpt_dir}: holds a training run already (resume it, or choose another folder)")
    if saved is None:
        return None, config
    stored = saved["train_config"]
    return saved, TrainConfig.parse({**stored, "epochs": max(config.epochs, stored["epochs"])})


def _horizons(config: TrainConfig, saved: dict[str, Any] | None,
              init: dict[str, Any] | None) -> tuple[dict[str, Any], TrainConfig]:
    """Where the window horizons come from: the saved run, the init checkpoint (whose obs type the run then
    takes, hence the config returned) or the config's network settings."""
    if saved is not None:
        return saved["policy_config"], config
    if init is not None:
        return init["config"].to_dict(), config.model_copy(update={"obs_type": init["config"].obs_type})
    return config.network(), config


def _policy_setup(ds: WindowDataset, config: TrainConfig, saved: dict[str, Any] | None, init: dict[str, Any] | None,
                  ckpt_dir: Path, init_from: str | Path | None) -> tuple[SIPConfig, Normalizer]:
    """The network config and normaliser: the saved run's or the init checkpoint's (their dims must match the
    data), else a new config from the data and the training options, and a normaliser fitted on the data."""
    if saved is not None:
        policy_cfg = SIPConfig.from_dict(saved["policy_config"], source=f"{ckpt_dir / TRAIN_STATE_NAME}")
        normalizer = Normalizer.from_dict(saved["normalizer"])
        where = ckpt_dir
    elif init is not None:
        policy_cfg, normalizer = init["config"], init["normalizer"]
        where = init_from
    else:
        task = str(getattr(ds.sources[0].store, "attrs", {}).get("env", "unknown"))
        fields = {"task": task, "obs_type": config.obs_type, "state_dim": ds.state_dim,
                  "action_dim": ds.action_dim, "interpolant": config.interpolant, "target": config.target,
                  **config.network()}
        return SIPConfig.from_dict(fields, source="training options"), ds.fit_normalizer()
    if policy_cfg.state_dim != ds.state_dim or policy_cfg.action_dim != ds.action_dim:
        what = "saved policy" if saved is not None else "policy"
        raise TrainingError(f"{where}: {what} has state/action dims {policy_cfg.state_dim}/"
                            f"{policy_cfg.action_dim}, the data has {ds.state_dim}/{ds.action_dim}")
    return policy_cfg, normalizer


class _Run:
    """One training run's state: model, EMA, optimiser, schedule, random generators and the loop position
    (epoch, batch in the epoch's shuffled order, optimiser step), with the steps that advance and save it."""

    def __init__(self, config: TrainConfig, policy_cfg: SIPConfig, normalizer: Normalizer, ds: WindowDataset,
                 progress: Progress | None) -> None:
        self.config, self.policy_cfg, self.normalizer, self.ds = config, policy_cfg, normalizer, ds
        self.progress = progress
        torch.manual_seed(config.seed)  # initial weights (overwritten on resume)
        self.model = SIPPolicy(policy_cfg, normalizer)
        self.model.train()
        self.ema = EMA(self.model, config.ema_power, config.ema_max)
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=config.lr, betas=config.betas,
                                           weight_decay=config.weight_decay)
        self.steps_per_epoch = math.ceil(len(ds) / config.batch_size)
        self.total_steps = self.steps_per_epoch * config.epochs
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, cosine_with_warmup(config.warmup_steps, self.total_steps))
        self.g_shuffle = torch.Generator().manual_seed(config.seed + 1)
        self.g_noise = torch.Generator().manual_seed(config.seed + 2)
        self.epoch, self.batch_pos, self.step = 0, 0, 0
        self.perm: torch.Tensor | None = None
        self.losses: list[float] = []
        self.elapsed_before = 0.0
        self.t0 = time.monotonic()
        self.title = f"{policy_cfg.task} {policy_cfg.obs_type} {policy_cfg.interpolant}/{policy_cfg.target}"

    def restore(self, saved: dict[str, Any] | None, init: dict[str, Any] | None, ckpt_dir: Path) -> None:
        """Continue a saved run bit for bit, or start from the init checkpoint's raw and EMA weights."""
        if saved is not None:
            self.model.load_state_dict(saved["model"])
            self.ema.load_state_dict(saved["ema"])
            self.optimizer.load_state_dict(saved["optimizer"])
            self.scheduler.load_state_dict(saved["scheduler"])
            self.g_shuffle.set_state(saved["g_shuffle"])
            self.g_noise.set_state(saved["g_noise"])
            self.epoch, self.batch_pos = int(saved["epoch"]), int(saved["batch_pos"])
            self.step = int(saved["step"])
            self.perm = saved["perm"]
            self.losses = [float(x) for x in saved["losses"].tolist()]
            self.elapsed_before = float(saved.get("elapsed_s", 0.0))
            if self.perm is not None and len(self.perm) != len(self.ds):
                raise TrainingError(f"{ckpt_dir}: saved run had {len(self.perm)} windows per epoch, the data has "
                                    f"{len(self.ds)}")
        elif init is not None:
            self.model.load_state_dict(init["model"])
            self.ema.model.load_state_dict(init["ema"])
        # The schedule's length follows the (possibly extended) epoch count.
        self.scheduler.lr_lambdas[0] = cosine_with_warmup(self.config.warmup_steps, self.total_steps)
        self.t0 = time.monotonic()

    def elapsed(self) -> float:
        return self.elapsed_before + time.monotonic() - self.t0

    def report(self, msg: str) -> None:
        if self.progress is not None:
            self.progress(min(self.step / max(self.total_steps, 1), 1.0), msg)

    def fit_epoch(self, should_stop: Callable[[], bool] | None, ckpt_dir: Path) -> None:
        """The rest of the current epoch's shuffled order (all of it unless resumed mid-epoch). A stop request
        saves the resumable state first."""
        if self.perm is None:
            self.perm = torch.randperm(len(self.ds), generator=self.g_shuffle)
        while self.batch_pos < self.steps_per_epoch:
            if should_stop is not None and should_stop():
                self.save(ckpt_dir, with_state=True)
                raise TrainingCancelled(f"stopped at epoch {self.epoch}, step {self.step}; resumable state in "
                                        f"{ckpt_dir}")
            self.fit_step()
            if self.step % 10 == 0 or self.batch_pos == self.steps_per_epoch:
                self.report(f"epoch {self.epoch + 1}/{self.config.epochs} "
                            f"loss {np.mean(self.losses[-self.steps_per_epoch:]):.4f}")
        self.epoch += 1
        self.batch_pos, self.perm = 0, None

    def fit_step(self) -> None:
        """One optimiser step on the next batch of the shuffled order, then the EMA update."""
        assert self.perm is not None
        bs = self.config.batch_size
        idx = self.perm[self.batch_pos * bs : (self.batch_pos + 1) * bs]
        batch = self.ds.batch(idx.numpy(), self.normalizer)
        loss = self.model.compute_loss(batch, generator=self.g_noise)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.ema.update(self.model)
        self.losses.append(float(loss.detach()))
        self.step += 1
        self.batch_pos += 1

    def state(self) -> dict[str, Any]:
        """Everything a resumed run needs to continue bit for bit."""
        return {
            "model": self.model.state_dict(), "ema": self.ema.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(), "g_shuffle": self.g_shuffle.get_state(),
            "g_noise": self.g_noise.get_state(), "epoch": self.epoch, "batch_pos": self.batch_pos,
            "step": self.step, "perm": self.perm, "losses": torch.tensor(self.losses, dtype=torch.float64),
            "train_config": self.config.to_dict(), "policy_config": self.policy_cfg.to_dict(),
            "normalizer": self.normalizer.to_dict(), "elapsed_s": self.elapsed(),
        }

    def save(self, directory: Path, with_state: bool) -> None:
        """A complete policy folder (EMA weights, loss plot), with train_state.pt when `with_state`."""
        extra: dict[str, Any] = {LOSS_PNG_NAME: lambda p: _plot_losses(self.losses, self.steps_per_epoch, p,
                                                                       self.title)}
        if with_state:
            state = self.state()
            extra[TRAIN_STATE_NAME] = lambda p: torch.save(state, p)
        self.ema.model.normalizer = self.normalizer
        self.ema.model.save_pretrained(directory, extra_files=extra)

    def result(self, out: Path) -> TrainResult:
        return TrainResult(out=out, epochs=self.epoch, steps=self.step,
                           final_loss=float(np.mean(self.losses[-self.steps_per_epoch:])),
                           elapsed_s=self.elapsed(), n_windows=len(self.ds), n_episodes=self.ds.n_episodes,
                           n_parameters=self.model.num_parameters(), losses=self.losses)
