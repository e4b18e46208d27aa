"""A `dasip difficulty label` document for the toy store (tests/support/app.py `write_toy_store`), written by the
policy library's own code (`relabel`, `write_labels`), with chosen per-seed gains instead of a replay."""

from __future__ import annotations

from typing import Any

# step -> the two inference seeds' gains; other contact steps gain [0.1, 0.05] (H, both seeds agree), the rest 0
GAINS = {25: [0.1, 0.0], 30: [0.1, 0.0], 15: [0.03, 0.0]}  # H by one seed of two; L by one seed of two


def toy_phase(step: int) -> str:
    return "I" if step < 10 else "N" if step < 20 else "C" if step < 35 else "E"


def toy_labels(store: str = "toy-store", env: str = "toy", episodes: int = 2, steps: int = 40,
               every: int = 1) -> dict[str, Any]:
    """Rows for every `every`-th step of each episode, labelled with the default threshold (0.02)."""
    from policy.runtime.difficulty import FORMAT, FORMAT_VERSION, SOURCE, relabel

    rows = []
    for e in range(episodes):
        for t in range(0, steps, every):
            gains = GAINS.get(t, [0.1, 0.05] if toy_phase(t) == "C" else [0.0, 0.0])
            gain = sum(gains) / len(gains)
            rows.append({"store": store, "episode": e, "episode_name": f"{store}/ep{e:04d}", "step": t,
                         "env_seed": e, "split": "train", "oracle_phase": toy_phase(t), "gain": gain,
                         "gains": gains, "divergence_px": 10 * gain, "cheap_reward": 0.5, "costly_reward": 0.5 + gain,
                         "cheap_success": 0.0, "costly_success": 0.0, "source": SOURCE})
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "created_at": "2026-01-01T00:00:00+00:00",
           "env": env, "store": {"path": f"/data/{store}", "name": store, "episodes": episodes},
           "checkpoint": "ckpt/pusht", "config": {}, "classes": ["L", "H"],
           "measure": {"cheap": "1:euler:ode", "costly": "25:euler:ode:euler", "horizon": 16}, "rows": rows}
    return relabel(doc, threshold=0.02)
