"""The stochastic interpolant policy: observation encoders, a conditional 1-D temporal U-Net, and SIPPolicy.

The U-Net follows Diffusion Policy's ConditionalUnet1D design (residual Conv1d/GroupNorm/Mish-or-SiLU blocks, FiLM
conditioning on [time embedding, observation features], strided down/transposed up sampling, skip
connections). Time is the interpolant's continuous t in [0, 1]: the sinusoidal embedding takes the float t
times `time_scale` and never rounds it, because SIP samplers query arbitrary t (Heun midpoints, t_eps ends).

`SIPPolicy.act(obs_history, triple, generator)` samples an action chunk with `policy.sip.sample` and returns
the executed part: chunk indices [n_obs_steps - 1, n_obs_steps - 1 + n_action_steps), i.e. the chunk is
aligned with the observation window and execution starts at the current step (Diffusion Policy's convention).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from policy.atomic import atomic_path
from policy.configuration_sip import SIPConfig, SIPConfigError, max_action_steps
from policy.normalize import Normalizer, NormalizerError

WEIGHTS_NAME = "model.safetensors"


class CheckpointError(ValueError):
    """A policy checkpoint folder that cannot be loaded (names the file and the problem)."""


# ---------------------------------------------------------------------------------------------- U-Net parts


class SinusoidalTimeEmbedding(nn.Module):
    """sin/cos features of the float t * scale (no integer cast)."""

    def __init__(self, dim: int, scale: float) -> None:
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)
        self.scale = float(scale)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        if t.dim() == 0:
            t = t.reshape(1)
        args = (t.to(self.freqs.dtype) * self.scale)[:, None] * self.freqs[None, :]
        return torch.cat([args.sin(), args.cos()], dim=-1)


def activation(name: str) -> nn.Module:
    # Diffusion Policy uses Mish; SiLU has the same smooth shape and its CPU kernel is about 5x faster
    # (fwd+bwd on a (256, 64, 16) tensor: Mish 9.5 ms, SiLU 1.7 ms, one thread here), which matters when
    # training on CPU. The choice is stored in config.json.
    return nn.Mish() if name == "mish" else nn.SiLU()


class Conv1dBlock(nn.Sequential):
    def __init__(self, cin: int, cout: int, kernel: int, groups: int, act: str = "mish") -> None:
        super().__init__(nn.Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout),
                         activation(act))


class CondResBlock1d(nn.Module):
    """Two conv blocks; FiLM (per-channel scale and bias from the conditioning vector) between them."""

    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int, groups: int, predict_scale: bool,
                 act: str = "mish") -> None:
        super().__init__()
        self.block0 = Conv1dBlock(cin, cout, kernel, groups, act)
        self.block1 = Conv1dBlock(cout, cout, kernel, groups, act)
        self.predict_scale = predict_scale
        self.film = nn.Sequential(activation(act), nn.Linear(cond_dim, cout * (2 if predict_scale else 1)))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()
        self.cout = cout

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block0(x)
        film = self.film(cond).unsqueeze(-1)
        if self.predict_scale:
            scale, bias = film[:, : self.cout], film[:, self.cout :]
            h = h * scale + bias
        else:
            h = h + film
        return self.block1(h) + self.skip(x)


class ConditionalUnet1d(nn.Module):
    """x (B, horizon, action_dim), t (B,) float, obs features (B, F) -> prediction (B, horizon, action_dim)."""

    def __init__(self, action_dim: int, obs_feature_dim: int, cfg: SIPConfig) -> None:
        super().__init__()
        d = cfg.time_embed_dim
        a = cfg.activation
        self.time_embed = nn.Sequential(
            SinusoidalTimeEmbedding(d, cfg.time_scale), nn.Linear(d, 4 * d), activation(a), nn.Linear(4 * d, d)
        )
        cond_dim = d + obs_feature_dim
        k, g, ps = cfg.kernel_size, cfg.n_groups, cfg.cond_predict_scale
        widths = [action_dim, *cfg.down_dims]
        pairs = list(zip(widths[:-1], widths[1:], strict=True))
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([
                CondResBlock1d(cin, cout, cond_dim, k, g, ps, a),
                CondResBlock1d(cout, cout, cond_dim, k, g, ps, a),
                nn.Identity() if last else nn.Conv1d(cout, cout, 3, stride=2, padding=1),
            ]))
        mid = cfg.down_dims[-1]
        self.mid = nn.ModuleList([CondResBlock1d(mid, mid, cond_dim, k, g, ps, a) for _ in range(2)])
        self.up = nn.ModuleList()
        # Every up level doubles the length back: the down path halved it once per level but the last.
        for cin, cout in reversed(pairs[1:]):
            self.up.append(nn.ModuleList([
                CondResBlock1d(cout * 2, cin, cond_dim, k, g, ps, a),
                CondResBlock1d(cin, cin, cond_dim, k, g, ps, a),
                nn.ConvTranspose1d(cin, cin, 4, stride=2, padding=1),
            ]))
        first = cfg.down_dims[0]
        self.final = nn.Sequential(Conv1dBlock(first, first, k, g, a), nn.Conv1d(first, action_dim, 1))

    def forward(self, x: torch.Tensor, t: torch.Tensor, obs_features: torch.Tensor) -> torch.Tensor:
        if torch.is_tensor(t) and t.dim() == 0:
            t = t.expand(x.shape[0])
        cond = torch.cat([self.time_embed(t), obs_features], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for res0, res1, down in self.down:
            h = res1(res0(h, cond), cond)
            skips.append(h)
            h = down(h)
        for res in self.mid:
            h = res(h, cond)
        for res0, res1, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(res1(res0(h, cond), cond))
        return self.final(h).transpose(1, 2)


# ---------------------------------------------------------------------------------------- observation encoders


class StateEncoder(nn.Module):
    """MLP over the flattened, normalised observation history; the raw history is passed along too."""

    def __init__(self, state_dim: int, n_obs_steps: int, hidden: int, feature_dim: int, act: str = "mish") -> None:
        super().__init__()
        din = state_dim * n_obs_steps
        self.mlp = nn.Sequential(nn.Linear(din, hidden), activation(act), nn.Linear(hidden, hidden), activation(act),
                                 nn.Linear(hidden, feature_dim))
        self.out_dim = din + feature_dim

    def forward(self, state: torch.Tensor) -> torch.Tensor:  # (B, To, S) normalised
        flat = state.flatten(1)
        return torch.cat([flat, self.mlp(flat)], dim=-1)


class SpatialSoftmax(nn.Module):
    """Feature map (B, C, H, W) -> K expected image coordinates (B, 2K) in [-1, 1] (Finn et al.'s keypoints)."""

    def __init__(self, channels: int, keypoints: int, height: int, width: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(channels, keypoints, 1)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1), persistent=False)

    def forward(self, fmap: torch.Tensor) -> torch.Tensor:
        logits = self.proj(fmap).flatten(2)  # (B, K, HW)
        attention = logits.softmax(dim=-1)
        return (attention @ self.grid).flatten(1)  # (B, K*2)


def _resnet18_groupnorm() -> nn.Module:
    import torchvision

    # GroupNorm instead of BatchNorm (Diffusion Policy): batch statistics interact badly with EMA weights.
    # No pretrained weights: nothing may be downloaded here.
    net = torchvision.models.resnet18(weights=None, norm_layer=lambda c: nn.GroupNorm(max(c // 16, 1), c))
    return nn.Sequential(*list(net.children())[:-2])  # drop avgpool and fc: keep the spatial map


class ImageEncoder(nn.Module):
    """uint8 images (N, H, W, 3) -> features (N, F): random crop (train) / centre crop (eval), ResNet-18, keypoints."""

    def __init__(self, image_size: int, crop_size: int, keypoints: int, feature_dim: int) -> None:
        super().__init__()
        self.crop = crop_size
        self.backbone = _resnet18_groupnorm()
        with torch.no_grad():
            fh, fw = self.backbone(torch.zeros(1, 3, crop_size, crop_size)).shape[-2:]
        self.pool = SpatialSoftmax(512, keypoints, fh, fw)
        self.head = nn.Sequential(nn.Linear(2 * keypoints, feature_dim), nn.ReLU())
        self.out_dim = feature_dim

    def crop_images(self, x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        n, _, h, w = x.shape
        c = self.crop
        if h == c and w == c:
            return x
        if not self.training:
            top, left = (h - c) // 2, (w - c) // 2
            return x[:, :, top : top + c, left : left + c]
        tops = torch.randint(0, h - c + 1, (n,), generator=generator)
        lefts = torch.randint(0, w - c + 1, (n,), generator=generator)
        rows = (tops[:, None] + torch.arange(c))[:, None, :, None].expand(n, 3, c, w)
        x = torch.gather(x, 2, rows.to(x.device))
        cols = (lefts[:, None] + torch.arange(c))[:, None, None, :].expand(n, 3, c, c)
        return torch.gather(x, 3, cols.to(x.device))

    def forward(self, images: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float() / 255.0
        x = self.crop_images(x, generator)
        return self.head(self.pool(self.backbone(x)))


# ------------------------------------------------------------------------------------------------------ policy


def _as_tensor(x: Any, dtype: torch.dtype | None = None) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    return t.to(dtype) if dtype is not None else t


class SIPPolicy(nn.Module):
    """Observation encoder + conditional U-Net + normaliser; samples action chunks with policy.sip."""

    def __init__(self, config: SIPConfig, normalizer: Normalizer | None = None) -> None:
        super().__init__()
        self.config = config
        self.normalizer = normalizer
        cfg = config
        feat = 0
        self.state_encoder: StateEncoder | None = None
        self.image_encoder: ImageEncoder | None = None
        if cfg.obs_type == "state" or cfg.use_state_with_image:
            self.state_encoder = StateEncoder(cfg.state_dim, cfg.n_obs_steps, cfg.state_hidden, cfg.state_feature_dim,
                                              cfg.activation)
            feat += self.state_encoder.out_dim
        if cfg.obs_type == "image":
            self.image_encoder = ImageEncoder(cfg.image_size, cfg.crop_size, cfg.image_keypoints, cfg.image_feature_dim)
            feat += self.image_encoder.out_dim * cfg.n_obs_steps
        self.net = ConditionalUnet1d(cfg.action_dim, feat, cfg)
        self._sip: tuple[Any, Any] | None = None

    # -- observations ------------------------------------------------------------------------------------
    def _split_obs(self, obs: Any) -> dict[str, torch.Tensor]:
        cfg = self.config
        if isinstance(obs, Mapping):
            out = {k: _as_tensor(v) for k, v in obs.items() if k in ("state", "image")}
        else:
            out = {"state": _as_tensor(obs)}
        if self.state_encoder is not None:
            if "state" not in out:
                raise ValueError("observation history needs 'state' (B, To, S)")
            s = out["state"]
            if s.dim() != 3 or s.shape[1] != cfg.n_obs_steps or s.shape[2] != cfg.state_dim:
                raise ValueError(f"state history must be (B, {cfg.n_obs_steps}, {cfg.state_dim}), got {tuple(s.shape)}")
        if self.image_encoder is not None:
            if "image" not in out:
                raise ValueError("observation history needs 'image' (B, To, H, W, 3) uint8")
            im = out["image"]
            if im.dim() != 5 or im.shape[1] != cfg.n_obs_steps or im.shape[-1] != 3:
                raise ValueError(f"image history must be (B, {cfg.n_obs_steps}, H, W, 3), got {tuple(im.shape)}")
        return out

    def encode(self, obs: Any, generator: torch.Generator | None = None, normalized: bool = False) -> torch.Tensor:
        """Observation history -> conditioning features (B, F). `normalized`: state already in [-1, 1]."""
        parts = self._split_obs(obs)
        dev = next(self.parameters()).device
        feats = []
        if self.state_encoder is not None:
            s = parts["state"].to(dev, torch.float32)
            if not normalized:
                s = self._norm()["state"].normalize(s)
            feats.append(self.state_encoder(s))
        if self.image_encoder is not None:
            im = parts["image"].to(dev)
            b, to = im.shape[:2]
            f = self.image_encoder(im.reshape(b * to, *im.shape[2:]), generator)
            feats.append(f.reshape(b, -1))
        return torch.cat(feats, dim=-1)

    def _norm(self) -> Normalizer:
        if self.normalizer is None:
            raise NormalizerError("this policy has no normaliser: train it or load a checkpoint")
        return self.normalizer

    # -- SIP plumbing ------------------------------------------------------------------------------------
    def sip(self) -> tuple[Any, Any]:
        """(interpolant, diffusion) objects from policy.sip for this config (built once)."""
        if self._sip is None:
            from policy import sip as sip_lib

            self._sip = (sip_lib.get_interpolant(self.config.interpolant),
                         sip_lib.Diffusion.parse(self.config.diffusion, self.config.diffusion_scale))
        return self._sip

    def model_fn(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The field the samplers call: the network's prediction of the configured target."""
        return self.net(x, t, cond)

    def compute_loss(self, batch: Mapping[str, Any], generator: torch.Generator | None = None) -> torch.Tensor:
        """Training loss on a normalised batch: {"state"/"image": (B, To, ...), "action": (B, horizon, A)}."""
        from policy import sip as sip_lib

        interpolant, _ = self.sip()
        target = self.config.target
        cond = self.encode(batch, generator=generator, normalized=True)
        x0 = _as_tensor(batch["action"], torch.float32).to(cond.device)
        ex = sip_lib.training_example(x0, interpolant, target, generator=generator)
        prediction = self.net(ex.x_t, ex.t, cond)
        return sip_lib.training_loss(prediction, x0, ex.eps, ex.t, interpolant, target).mean()

    @torch.no_grad()
    def sample_chunk(self, obs_history: Any, triple: Any, generator: torch.Generator | None = None,
                     ) -> tuple[np.ndarray, int]:
        """The whole predicted chunk (B, horizon, A), unnormalised, and the NFE spent."""
        from policy import sip as sip_lib
        from policy.triple import Triple

        triple = Triple.parse(triple)
        was_training = self.training
        self.eval()
        try:
            cond = self.encode(obs_history)
            b = cond.shape[0]
            x_init = torch.randn(b, self.config.horizon, self.config.action_dim, generator=generator).to(cond.device)
            interpolant, diffusion = self.sip()
            result = sip_lib.sample(self.model_fn, x_init, triple, interpolant, self.config.target,
                                    generator=generator, cond=cond, diffusion=diffusion)
        finally:
            self.train(was_training)
        actions = self._norm()["action"].unnormalize(result.x.float()).cpu().numpy()
        return actions.astype(np.float32), int(result.nfe)

    def act(self, obs_history: Any, triple: Any, generator: torch.Generator | None = None) -> tuple[np.ndarray, int]:
        """obs_history (B, To, S) array, or a dict with "state" / "image" histories -> (actions (B, Ta, A), nfe).

        The actions are float32 numpy, unnormalised, to be executed in order starting at the current step;
        Ta is the triple's horizon (`10:euler:ode@4`: 4 actions), else the config's n_action_steps.
        """
        from policy.triple import Triple

        triple = Triple.parse(triple)
        n = triple.actions_for(self.config.n_action_steps)
        most = max_action_steps(self.config.horizon, self.config.n_obs_steps)
        if n > most:
            raise ValueError(f"triple {triple}: {n} actions per call, this checkpoint executes at most {most} "
                             f"(horizon {self.config.horizon}, {self.config.n_obs_steps} observed steps)")
        chunk, nfe = self.sample_chunk(obs_history, triple, generator)
        start = self.config.first_action
        return chunk[:, start : start + n], nfe

    def with_action_steps(self, n: int | None) -> SIPPolicy:
        """This network executing `n` actions per call (None: as trained); shares the weights, never copies them.

        The execution horizon is an inference choice: the chunk's horizon is what training fixed, and any
        n <= horizon - n_obs_steps + 1 reads a prefix of it (fewer actions: more calls, a more reactive policy).
        """
        if n is None or n == self.config.n_action_steps:
            return self
        config = dataclasses.replace(self.config, n_action_steps=n)  # validated on construction
        view = copy.copy(self)  # a shallow copy: same parameters and normaliser, its own config
        view.config = config
        return view

    # -- checkpoint folder -------------------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path, extra_files: Mapping[str, Any] | None = None) -> Path:
        """Write config.json, model.safetensors (this module's weights: pass the EMA copy) and normalizer.json.

        Written into a temporary folder beside `directory`, then swapped in, so a crash never leaves a
        half-written checkpoint. `extra_files`: name -> bytes or a callable(path) that writes the file.
        """
        from safetensors.torch import save_file

        directory = Path(directory)
        with atomic_path(directory, folder=True) as tmp:
            self.config.save(tmp)
            self._norm().save(tmp)
            state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
            save_file(state, str(tmp / WEIGHTS_NAME), metadata={"format": "pt"})
            for name, content in (extra_files or {}).items():
                if callable(content):
                    content(tmp / name)
                else:
                    (tmp / name).write_bytes(content)
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | Path, device: str | torch.device = "cpu") -> SIPPolicy:
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        directory = Path(directory)
        if not directory.is_dir():
            raise CheckpointError(f"{directory}: no such checkpoint folder")
        try:
            config = SIPConfig.load(directory)
            normalizer = Normalizer.load(directory)
        except (SIPConfigError, NormalizerError) as exc:
            raise CheckpointError(str(exc)) from None
        weights = directory / WEIGHTS_NAME
        if not weights.is_file():
            raise CheckpointError(f"{weights}: missing")
        try:
            state = load_file(str(weights))
        except (SafetensorError, OSError, ValueError) as exc:
            raise CheckpointError(f"{weights}: unreadable ({exc})") from None
        policy = cls(config, normalizer)
        try:
            policy.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            first = str(exc).splitlines()[0]
            raise CheckpointError(f"{weights}: weights do not match {directory / 'config.json'} ({first})") from None
        for key in ("state", "action") if config.obs_type == "state" or config.use_state_with_image else ("action",):
            if key not in normalizer:
                raise CheckpointError(f"{directory / 'normalizer.json'}: no statistics for {key!r}")
        if normalizer["action"].dim != config.action_dim:
            raise CheckpointError(f"{directory / 'normalizer.json'}: action has {normalizer['action'].dim} dims, "
                                  f"config says {config.action_dim}")
        return policy.to(device).eval()

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def with_action_steps(policy: Any, n: int | None, error: type[Exception] = ValueError) -> Any:
    """`policy` executing `n` actions per call (None: unchanged); a bad `n` raises `error` naming the range."""
    if n is None:
        return policy
    cfg = policy.config
    most = max_action_steps(cfg.horizon, cfg.n_obs_steps)
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= most:
        raise error(f"action_steps: must be an integer in 1..{most} for this checkpoint (horizon {cfg.horizon}, "
                    f"{cfg.n_obs_steps} observed steps), got {n!r}")
    if not hasattr(policy, "with_action_steps"):
        raise error("action_steps: this policy cannot change how many actions it executes")
    return policy.with_action_steps(n)


def count_parameters(config: SIPConfig) -> int:
    return SIPPolicy(config).num_parameters()


__all__ = ["SIPPolicy", "SIPConfig", "ConditionalUnet1d", "SinusoidalTimeEmbedding", "CheckpointError",
           "count_parameters", "WEIGHTS_NAME"]
