"""A SIP network small enough to train for a few hundred steps in seconds on one thread, and a random Push-T
policy of that size."""

from __future__ import annotations

import numpy as np

TINY = {"down_dims": [16, 32], "kernel_size": 3, "time_embed_dim": 16, "state_hidden": 32, "state_feature_dim": 16}


def tiny_policy(seed: int = 0, interpolant: str = "linear", target: str = "velocity", obs_type: str = "state"):
    """A random TINY Push-T policy, in eval mode."""
    import torch

    from policy.modeling_sip import SIPConfig, SIPPolicy
    from policy.normalize import MinMax, Normalizer

    torch.manual_seed(seed)
    extra = {"image_size": 24, "crop_size": 20, "image_keypoints": 4, "image_feature_dim": 8} if obs_type == "image" else {}
    cfg = SIPConfig(task="pusht", interpolant=interpolant, target=target, obs_type=obs_type, **TINY, **extra)
    # actions in the middle of the Push-T world, so a random net moves the disk about
    norm = Normalizer({"state": MinMax(np.zeros(18), np.full(18, 512.0)),
                       "action": MinMax(np.full(2, 150.0), np.full(2, 360.0))})
    return SIPPolicy(cfg, norm).eval()
