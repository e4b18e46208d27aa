"""One network's training: a loop over epochs of named steps (build, resume, train one epoch, validate, keep the
best, checkpoint), with early stopping on the monitored validation score.

All randomness is drawn inside a forked, seeded torch RNG, and the state after every epoch (weights, optimizer,
RNG, loop counters) can be saved, so a resumed fit ends with the weights an uninterrupted one would.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from classifiers.cnn import build_model, load_backbone_weights
from classifiers.errors import Cancelled
from classifiers.params import TrainParams
from classifiers.preprocess import Preprocessing
from classifiers.training.augment import augmenter
from classifiers.training.balance import class_balance_weights, prior_adjustment, sample_weights
from classifiers.training.resume import load_fit_state, own_rng, save_fit_state, set_rng_state

Report = Callable[[float, str], None]
ShouldStop = Callable[[], bool]
TrainBatch = Callable[[np.ndarray], torch.Tensor]


@dataclass(frozen=True)
class FitSetting:
    """What every fit of one training run shares: the frames, targets, network and recipe."""

    prepared: torch.Tensor  # every frame resized (and equalised), uint8 (N, 3, S, S)
    soft: np.ndarray  # (N, C) targets
    spec: dict[str, Any]  # build_model's network spec
    pre: Preprocessing
    params: TrainParams
    seed: int
    device: torch.device
    fingerprint: str
    # the training batch of some rows when it is not prepared[rows] (noise augmentation); validation always
    # reads prepared
    train_batch: TrainBatch | None = None


@dataclass
class FitResult:
    model: nn.Module
    history: list[dict[str, float | None]]
    epochs_run: int
    best_epoch: int
    stopped_early: bool
    seconds: float
    class_weights: list[float]
    resumed_from_epoch: int
    pretrained: dict[str, Any] | None
    prior_adjustment: list[float]


@dataclass
class _Net:
    """The objects one fit trains with, built from the setting and its rows."""

    model: nn.Module
    opt: torch.optim.Optimizer
    pretrained: dict[str, Any] | None
    class_weights: np.ndarray
    weight: torch.Tensor | None  # per-class loss weights when class weighting is on
    draw: torch.Tensor  # per-sample draw weights of the balanced sampling
    adjust: torch.Tensor  # logit adjustment of the prior correction (zeros when off)
    augment: Callable[[torch.Tensor], torch.Tensor] | None
    y_all: torch.Tensor
    x_val: torch.Tensor | None
    y_val: torch.Tensor


def soft_cross_entropy(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    """Categorical cross-entropy against (B, C) distributions; class weights scale each class's term
    and the mean is over the batch (Keras' class_weight)."""
    logp = F.log_softmax(logits, dim=1)
    terms = target * logp if weight is None else target * weight * logp
    return -terms.sum(dim=1).mean()


def output_layer(model: nn.Module) -> nn.Linear:
    # the classification layer is the last Linear registered (PaperCNN's head[-1], ResNet-18's fc)
    return [m for m in model.modules() if isinstance(m, nn.Linear)][-1]


def fit(setting: FitSetting, train_idx: np.ndarray, val_idx: np.ndarray, ckpt: Path | None, report: Report,
        should_stop: ShouldStop | None) -> FitResult:
    """Train one network on ``train_idx``, early-stopped on ``val_idx``; ``report(fraction_of_this_fit, message)``.
    ``ckpt``: where the state after every epoch is kept and resumed from."""
    t0 = time.perf_counter()
    params = setting.params
    with own_rng(setting.seed, setting.device):
        net = _build(setting, train_idx, val_idx)
        state, resumed = _resume(net, setting, ckpt, report)
        while not state["done"] and state["epoch"] < params.epochs:
            if should_stop is not None and should_stop():
                raise Cancelled(f"cancelled before epoch {state['epoch'] + 1}")
            train_loss = _train_epoch(net, setting, train_idx, state["epoch"], should_stop)
            epoch = state["epoch"] + 1
            entry, score = _validate(net, setting, epoch, train_loss)
            stop_early = _keep_best(net, state, entry, score, params)
            if ckpt is not None:
                save_fit_state(ckpt, setting.fingerprint, net.model, net.opt, setting.device, state)
            fraction = 1.0 if state["done"] else epoch / params.epochs
            report(fraction, _epoch_message(entry, params, state, stop_early))
    return _finish(net, state, setting, t0, resumed)


def _build(setting: FitSetting, train_idx: np.ndarray, val_idx: np.ndarray) -> _Net:
    params, device = setting.params, setting.device
    model = build_model(setting.spec)
    pretrained = load_backbone_weights(model, params.pretrained_weights) if params.pretrained_weights else None
    # channels-last: about a third faster on CPU for these small convolutions (and max-pooling)
    model.to(device, memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=params.lr, weight_decay=params.weight_decay)
    train_soft = setting.soft[train_idx]
    cw = class_balance_weights(train_soft)
    y_all = torch.tensor(setting.soft, dtype=torch.float32)
    return _Net(
        model=model, opt=opt, pretrained=pretrained, class_weights=cw,
        weight=torch.tensor(cw, dtype=torch.float32, device=device) if params.class_weighting else None,
        draw=torch.tensor(sample_weights(train_soft), dtype=torch.float64),
        adjust=torch.tensor(prior_adjustment(train_soft, params.balanced_sampling, params.class_weighting)
                            if params.prior_correction else np.zeros(train_soft.shape[1]), dtype=torch.float32),
        augment=augmenter(params), y_all=y_all,
        x_val=setting.pre.normalize(setting.prepared[val_idx]) if len(val_idx) else None, y_val=y_all[val_idx],
    )


def _resume(net: _Net, setting: FitSetting, ckpt: Path | None, report: Report) -> tuple[dict[str, Any], int]:
    """The loop state to start from (a fresh one, or the saved one with weights, optimizer and RNG restored),
    and the epoch it resumes after."""
    state: dict[str, Any] = {"epoch": 0, "history": [], "best_val": float("inf"), "best_epoch": 0,
                             "bad_epochs": 0, "best_state": None, "done": False}
    saved = load_fit_state(ckpt, setting.fingerprint) if ckpt is not None else None
    if saved is None:
        return state, 0
    net.model.load_state_dict(saved["model"])
    net.opt.load_state_dict(saved["optimizer"])
    set_rng_state(saved["rng"], setting.device)
    state = {k: saved[k] for k in state}
    resumed = int(state["epoch"])
    report(1.0 if state["done"] else resumed / setting.params.epochs, f"resumed after epoch {resumed}")
    return state, resumed


def _train_epoch(net: _Net, setting: FitSetting, train_idx: np.ndarray, epoch: int,
                 should_stop: ShouldStop | None) -> float:
    """One pass over a (balanced or shuffled) draw of the training rows -> the mean training loss."""
    params = setting.params
    n_train, bs = len(train_idx), params.batch_size
    order = (torch.multinomial(net.draw, n_train, replacement=True) if params.balanced_sampling
             else torch.randperm(n_train))
    net.model.train()
    total, seen = 0.0, 0
    for b, start in enumerate(range(0, n_train, bs)):
        if should_stop is not None and b % params.check_every == 0 and b and should_stop():
            raise Cancelled(f"cancelled in epoch {epoch + 1}")
        pick = order[start:start + bs].numpy()
        if len(pick) < 2:  # BatchNorm cannot train on one sample; it is drawn again next epoch
            continue
        rows = train_idx[pick]
        total += _train_batch(net, setting, rows) * len(rows)
        seen += len(rows)
    return round(total / max(seen, 1), 6)


def _train_batch(net: _Net, setting: FitSetting, rows: np.ndarray) -> float:
    """One optimizer step on the given rows -> its loss."""
    if setting.train_batch is not None:
        xb = setting.train_batch(rows)
    else:
        xb = setting.prepared[torch.from_numpy(rows)]
    if net.augment is not None:
        xb = net.augment(xb)
    xb = setting.pre.normalize(xb).to(setting.device).contiguous(memory_format=torch.channels_last)
    yb = net.y_all[torch.from_numpy(rows)].to(setting.device)
    loss = soft_cross_entropy(net.model(xb), yb, net.weight)
    net.opt.zero_grad(set_to_none=True)
    loss.backward()
    net.opt.step()
    return loss.item()


def _validate(net: _Net, setting: FitSetting, epoch: int, train_loss: float,
              ) -> tuple[dict[str, float | None], float | None]:
    """The epoch's history entry (training loss; validation loss, accuracy and balanced accuracy of the
    prior-adjusted outputs) and the monitored score, lower is better (None without a validation split)."""
    entry: dict[str, float | None] = {"epoch": epoch, "train_loss": train_loss, "val_loss": None,
                                      "val_accuracy": None, "val_balanced_accuracy": None}
    if net.x_val is None:
        return entry, None
    x_val, model = net.x_val, net.model
    model.eval()
    with torch.inference_mode():
        logits = torch.cat([model(x_val[i:i + 256].to(setting.device).contiguous(
                                memory_format=torch.channels_last)).float().cpu()
                            for i in range(0, len(x_val), 256)]) + net.adjust
    val_loss = float(soft_cross_entropy(logits, net.y_val, None))
    entry["val_loss"] = round(val_loss, 6)
    pred, given = logits.argmax(1), net.y_val.argmax(1)
    entry["val_accuracy"] = round(float((pred == given).float().mean()), 6)
    recalls = [float((pred[given == c] == c).float().mean()) for c in given.unique()]
    entry["val_balanced_accuracy"] = round(float(np.mean(recalls)), 6)
    # accuracies enter negated; the loss unrounded
    params = setting.params
    return entry, val_loss if params.monitor == "val_loss" else -float(entry[params.monitor] or 0.0)


def _keep_best(net: _Net, state: dict[str, Any], entry: dict[str, Any], score: float | None,
               params: TrainParams) -> bool:
    """Record the epoch in ``state``: the best weights by the monitored score, the epochs since, and whether
    the fit is done (the best weights then loaded back). Returns whether it stopped early."""
    epoch = int(entry["epoch"])
    if score is not None:
        if score < state["best_val"]:
            state["best_val"], state["best_epoch"], state["bad_epochs"] = score, epoch, 0
            state["best_state"] = {k: v.detach().cpu().clone() for k, v in net.model.state_dict().items()}
        else:
            state["bad_epochs"] += 1
    else:
        state["best_epoch"] = epoch
    state["history"].append(entry)
    state["epoch"] = epoch
    stop_early = score is not None and state["bad_epochs"] >= params.patience
    if stop_early or epoch >= params.epochs:
        state["done"] = True
        if state["best_state"] is not None:
            net.model.load_state_dict(state["best_state"])
    return stop_early


def _epoch_message(entry: dict[str, Any], params: TrainParams, state: dict[str, Any], stop_early: bool) -> str:
    msg = f"epoch {entry['epoch']}/{params.epochs} train loss {entry['train_loss']:.4f}"
    if entry["val_loss"] is not None:
        msg += f" val loss {entry['val_loss']:.4f} val acc {entry['val_accuracy']:.3f}"
    if stop_early:
        msg += f" (early stop, best epoch {state['best_epoch']})"
    return msg


def _finish(net: _Net, state: dict[str, Any], setting: FitSetting, t0: float, resumed: int) -> FitResult:
    params, model = setting.params, net.model
    model.eval()
    if params.prior_correction:  # folded in after the loop: a resumed finished run must not add it twice
        with torch.no_grad():
            output_layer(model).bias.add_(net.adjust.to(setting.device))
    return FitResult(model=model.cpu(), history=list(state["history"]), epochs_run=int(state["epoch"]),
                     best_epoch=int(state["best_epoch"]),
                     stopped_early=bool(state["done"]) and int(state["epoch"]) < params.epochs,
                     seconds=round(time.perf_counter() - t0, 3),
                     class_weights=[round(float(w), 6) for w in net.class_weights],
                     resumed_from_epoch=resumed, pretrained=net.pretrained,
                     prior_adjustment=[round(float(v), 6) for v in net.adjust])
