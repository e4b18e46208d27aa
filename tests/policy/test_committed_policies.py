"""The committed SIP checkpoints in closed loop on their test seeds: a broken file, a normaliser that no
longer matches the observation, or a change to the sampler or the env that the checkpoints depend on shows up
here as lost episodes. Small samples of the benchmark's protocol (bench/action_steps.py, docs/policy.md), with
thresholds well below what the benchmarks measure, and a check that the budget matters for the v2 policy
(what lets DASIP's classifier show its value). The Can checkpoint gets a 5-episode smoke run."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2] / "checkpoints"
EPISODES = 10


def _success(name: str, env: str, triple: str, action_steps: int | None = None, episodes: int = EPISODES) -> int:
    from policy.evaluate import evaluate
    from policy.modeling_sip import SIPPolicy

    policy = SIPPolicy.from_pretrained(ROOT / name)
    r = evaluate(policy, env, episodes=episodes, seed=100000, triple=triple, vector=episodes, sample_seed=0,
                 action_steps=action_steps)
    assert r["episodes"] == episodes
    return int(r["n_success"])


def test_pusht_v2_reaches_the_goal_and_needs_its_budget() -> None:
    # the goal (80% at the best fixed triple); here 10/10, the 50-episode benchmark ~0.97
    assert _success("pusht_lowdim_v2", "pusht", "10:euler:ode", action_steps=4) >= 7
    # with the 8 actions per call it was trained for, one Euler step loses episodes that ten win (here 7 vs 9)
    rich = _success("pusht_lowdim_v2", "pusht", "10:euler:ode")
    poor = _success("pusht_lowdim_v2", "pusht", "1:euler:ode")
    assert poor < rich, (poor, rich)


def test_the_first_pusht_checkpoint_still_succeeds() -> None:
    # 50-episode benchmark: 0.58 at 10 Euler steps, 8 actions per call (Lift's checkpoint is exercised by the
    # DASIP benchmark; its robosuite envs take most of a minute to build here)
    assert _success("pusht_lowdim", "pusht", "10:euler:ode") >= 3


def test_the_can_checkpoint_places_the_can() -> None:
    # 50-episode benchmark (docs/results.md): 100% already at one Euler step, so one step is what is checked;
    # 5 episodes because each robosuite env takes seconds to build
    assert _success("can_lowdim", "can", "1:euler:ode", episodes=5) >= 3
