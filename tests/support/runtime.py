"""Push-T phases as classifier classes, a triple per class, real Push-T frames labelled by the oracle, and a
scripted classifier for exact rule tests."""

from __future__ import annotations

import numpy as np

CLASSES = ["I", "N", "C", "E"]
MAPPING = {"I": "1:euler:ode:none", "N": "5:euler:ode:none", "C": "10:heun:sde:tweedie", "E": "1:euler:ode:none"}


def expert_frames(episodes: int = 3, every: int = 2, size: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """Frames of the scripted Push-T expert every `every` steps (and the last one), labelled by the oracle phase."""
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
