"""Fixtures for the runtime tests: a tiny random Push-T policy checkpoint and a tiny CNN artifact trained for
a few epochs on real Push-T frames (scripted expert, oracle phases as labels)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

TINY = {"down_dims": [16, 32], "kernel_size": 3, "time_embed_dim": 16, "state_hidden": 32, "state_feature_dim": 16}
CLASSES = ["I", "N", "C", "E"]
MAPPING = {"I": "1:euler:ode:none", "N": "5:euler:ode:none", "C": "10:heun:sde:tweedie", "E": "1:euler:ode:none"}


def tiny_policy(seed: int = 0, interpolant: str = "linear", target: str = "velocity", obs_type: str = "state"):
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


@pytest.fixture(scope="session")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random tiny policy written and read back through the real checkpoint code."""
    path = tmp_path_factory.mktemp("ckpt") / "pusht_tiny"
    tiny_policy().save_pretrained(path)
    return path


@pytest.fixture(scope="session")
def policy(ckpt: Path):
    from policy.modeling_sip import SIPPolicy

    return SIPPolicy.from_pretrained(ckpt)


def expert_frames(episodes: int = 3, every: int = 2, size: int = 96) -> tuple[np.ndarray, np.ndarray]:
    from policy.envs import make_env
    from policy.envs.oracle import phase
    from policy.experts import make_expert

    env = make_env("pusht", max_steps=200)
    expert = make_expert("pusht", seed=0)
    images, labels = [], []
    for e in range(episodes):
        env.reset(e)
        expert.reset(e)
        done, t = False, 0
        while not done:
            if t % every == 0:
                images.append(env.render(size))
                labels.append(CLASSES.index(phase("pusht", env.privileged())))
            _, _, done, _ = env.step(expert.act(env))
            t += 1
        images.append(env.render(size))
        labels.append(CLASSES.index(phase("pusht", env.privileged())))
    env.close()
    return np.stack(images), np.asarray(labels, dtype=np.int64)


@pytest.fixture(scope="session")
def cnn_artifact(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from classifiers.training import LabelledFrames, train_classifier

    images, labels = expert_frames()
    rng = np.random.default_rng(0)
    split = rng.choice(["train", "val", "test"], size=len(labels), p=[0.7, 0.15, 0.15])
    out = tmp_path_factory.mktemp("artifacts") / "cnn"
    return train_classifier(LabelledFrames(images, labels, split, CLASSES, MAPPING),
                            out, kind="cnn", seed=0, epochs=3, patience=3,
                            latency_runs=3, device="cpu")


@pytest.fixture(scope="session")
def cnn_spec(cnn_artifact: Path):
    from classifiers.artifact import load_artifact, read_manifest
    from policy.runtime import ClassifierSpec

    manifest = read_manifest(cnn_artifact)
    return ClassifierSpec("cnn", load_artifact(cnn_artifact), manifest.mapping, source=str(cnn_artifact),
                          kind=manifest.kind)


class Scripted:
    """A classifier (the runtime's protocol) whose probabilities are given per call: for exact rule tests."""

    def __init__(self, classes: list[str], rows: list[list[float]]) -> None:
        self.classes = classes
        self.rows = [np.asarray(r, dtype=np.float32) for r in rows]
        self.calls = 0

    def predict(self, images: np.ndarray) -> np.ndarray:
        row = self.rows[min(self.calls, len(self.rows) - 1)]
        self.calls += 1
        return np.repeat(row[None], len(images), axis=0)
