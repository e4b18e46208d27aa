"""`dasip policy train/eval/dagger` end to end on tiny checkpoints and the real Push-T simulator."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from app.cli import commands_policy  # noqa: F401  (registers the commands)
from app.cli.groups import CliError, root
from policy.episodes import EpisodeStore
from policy.evaluate import EvaluationError, evaluate, wilson_interval
from policy.modeling_sip import SIPPolicy
from policy.train import TrainConfig, train
from tests.support.policy import TINY

runner = CliRunner()


def _invoke(args: list[str]):
    result = runner.invoke(root, args, catch_exceptions=True)
    return result


@pytest.fixture(scope="module")
def pusht_ckpt(pusht_like_store, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ck") / "pusht_tiny"
    train(pusht_like_store, out, TrainConfig(epochs=1, batch_size=32, warmup_steps=2, policy=dict(TINY)))
    return out


def test_cli_train_writes_a_checkpoint(synthetic_store, tmp_path) -> None:
    out = tmp_path / "ck"
    res = _invoke(["policy", "train", "--data", str(synthetic_store), "--out", str(out), "--interpolant", "gvp",
                   "--target", "velocity", "--epochs", "1", "--batch-size", "32", "--down-dims", "16,32",
                   "--kernel-size", "3"])
    assert res.exit_code == 0, res.output
    pol = SIPPolicy.from_pretrained(out)
    assert pol.config.interpolant == "gvp" and pol.config.down_dims == (16, 32)
    # Continue the same run to 2 epochs.
    res = _invoke(["policy", "train", "--data", str(synthetic_store), "--out", str(out), "--epochs", "2",
                   "--resume"])
    assert res.exit_code == 0, res.output
    assert "2 epochs" in res.output


def test_cli_errors_are_one_line(synthetic_store, tmp_path) -> None:
    res = _invoke(["policy", "train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert isinstance(res.exception, CliError) and "no such folder" in str(res.exception)
    res = _invoke(["policy", "train", "--data", str(synthetic_store), "--out", str(tmp_path / "o"),
                   "--interpolant", "cosine"])
    assert isinstance(res.exception, CliError) and "--interpolant" in str(res.exception)
    res = _invoke(["policy", "eval", "--ckpt", str(tmp_path / "none"), "--env", "pusht", "--json",
                   str(tmp_path / "r.json")])
    assert isinstance(res.exception, CliError) and "no such checkpoint" in str(res.exception)
    # the options are EvalConfig's fields: the model's message, naming the option, before anything loads
    res = _invoke(["policy", "eval", "--ckpt", str(tmp_path / "none"), "--env", "pusht", "--json",
                   str(tmp_path / "r.json"), "--triple", "3:warp:ode"])
    assert isinstance(res.exception, CliError) and str(res.exception).startswith("--triple: unknown solver 'warp'")
    res = _invoke(["policy", "eval", "--ckpt", str(tmp_path / "none"), "--json", str(tmp_path / "r.json")])
    assert isinstance(res.exception, CliError) and str(res.exception) == "--env: is required"
    assert not (tmp_path / "r.json").exists()


def test_cli_eval_runs_pusht_and_writes_json_and_videos(pusht_ckpt, tmp_path) -> None:
    out = tmp_path / "res.json"
    res = _invoke(["policy", "eval", "--ckpt", str(pusht_ckpt), "--env", "pusht", "--episodes", "2",
                   "--seed", "100000", "--triple", "2:heun:ode", "--vector", "2", "--json", str(out),
                   "--video", str(tmp_path / "vid"), "--max-steps", "20"])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data["episodes"] == 2 and data["seeds"] == [100000, 100001]
    assert data["triple"] == "2:heun:ode:none" and data["triple_nfe"] == 4
    assert data["per_call"]["nfe_median"] == 4 and data["per_call"]["wall_ms_median"] > 0
    for ep in data["per_episode"]:
        assert ep["steps"] == 20 and ep["calls"] == 3  # 8 + 8 + 4 steps
        assert ep["nfe"] == 12
        assert 0.0 <= ep["max_coverage"] <= 1.0
        video = tmp_path / "vid" / ep["video"]
        assert video.is_file() and video.stat().st_size > 1000
    import av

    with av.open(str(tmp_path / "vid" / data["per_episode"][0]["video"])) as c:
        assert sum(1 for _ in c.decode(video=0)) == 21  # the first frame and one per step


def test_evaluate_is_reproducible_and_batched(pusht_ckpt) -> None:
    pol = SIPPolicy.from_pretrained(pusht_ckpt)
    with pytest.raises(EvaluationError, match="episodes: must be an integer, got True"):
        evaluate(pol, "pusht", episodes=True)
    a = evaluate(pol, "pusht", episodes=3, vector=3, triple="1:euler:ode", max_steps=16, sample_seed=5)
    b = evaluate(pol, "pusht", episodes=3, vector=3, triple="1:euler:ode", max_steps=16, sample_seed=5)
    assert [e["max_coverage"] for e in a["per_episode"]] == [e["max_coverage"] for e in b["per_episode"]]
    assert a["per_call"]["batch_median"] == 3 and a["per_call"]["calls"] == 2


def test_wilson_interval() -> None:
    lo, hi = wilson_interval(40, 50)
    assert lo == pytest.approx(0.670, abs=2e-3) and hi == pytest.approx(0.888, abs=2e-3)


def test_dagger_relabels_visited_states_with_the_expert(pusht_ckpt, tmp_path) -> None:
    from policy.dagger import collect
    from policy.envs import make_env
    from policy.experts import make_expert

    pol = SIPPolicy.from_pretrained(pusht_ckpt)
    info = collect(pol, "pusht", tmp_path / "dg", episodes=2, seed=200000, triple="1:euler:ode", vector=2,
                   max_steps=24)
    store = EpisodeStore.open(tmp_path / "dg")
    assert store.n_episodes == 2 and info["steps"] == store.n_steps == 48
    assert store.attrs["source"] == "dagger"
    # Replaying the policy's executed actions is not possible here, so check the labels on the first steps:
    # the first stored state is the reset state, labelled with what a fresh expert does there.
    ep = store.episode(0)
    env = make_env("pusht")
    obs = env.reset(200000)
    np.testing.assert_allclose(ep["state"][0], obs["state"])
    expert = make_expert("pusht", 200000)
    expert.reset(200000)
    np.testing.assert_allclose(ep["action"][0], expert.act(env), rtol=1e-5)
    env.close()
    # The relabelled store trains together with the original data.
    res = train([tmp_path / "dg"], tmp_path / "ck2",
                TrainConfig(epochs=1, batch_size=16, warmup_steps=1), init_from=pusht_ckpt)
    assert res.steps >= 1 and torch.isfinite(torch.tensor(res.losses)).all()


def test_dagger_rejects_a_bad_learning_rate_before_any_rollout(pusht_ckpt, pusht_like_store, tmp_path) -> None:
    out = tmp_path / "dg"
    result = _invoke(["policy", "dagger", "--ckpt", str(pusht_ckpt), "--data", str(pusht_like_store),
                      "--env", "pusht", "--out", str(out), "--rounds", "1", "--episodes", "1", "--lr", "0"])
    assert result.exit_code != 0
    assert isinstance(result.exception, CliError) and "lr must be > 0" in str(result.exception)
    assert not out.exists() or not any(out.iterdir())


def test_dagger_round_trains_at_the_given_learning_rate(pusht_ckpt, pusht_like_store, tmp_path) -> None:
    from policy.dagger import dagger
    from policy.train import load_train_state

    rounds = dagger(pusht_ckpt, [pusht_like_store], "pusht", tmp_path / "dg", rounds=1, episodes_per_round=1,
                    epochs_per_round=1, vector=1, lr=3e-4, triple="1:euler:ode")
    saved = load_train_state(rounds[0].checkpoint)
    assert saved is not None and saved["train_config"]["lr"] == pytest.approx(3e-4)


def test_action_steps_sets_how_many_actions_a_call_executes(pusht_ckpt, tmp_path) -> None:
    """The execution horizon is an inference choice: the same weights, fewer actions per call, more calls."""
    pol = SIPPolicy.from_pretrained(pusht_ckpt)
    view = pol.with_action_steps(4)
    assert view.config.n_action_steps == 4 and pol.config.n_action_steps == 8
    assert next(view.parameters()) is next(pol.parameters())  # a view, not a copy of the weights
    obs = np.zeros((2, pol.config.n_obs_steps, pol.config.state_dim), np.float32)
    gen = torch.Generator().manual_seed(0)
    full, _ = pol.act(obs, "1:euler:ode", torch.Generator().manual_seed(0))
    part, _ = view.act(obs, "1:euler:ode", gen)
    assert part.shape == (2, 4, 2) and np.allclose(part, full[:, :4])  # a prefix of the same chunk
    r = evaluate(pol, "pusht", episodes=1, vector=1, triple="1:euler:ode", max_steps=20, action_steps=4)
    assert r["action_steps"] == 4 and r["per_episode"][0]["calls"] == 5  # 20 steps / 4
    assert pol.config.n_action_steps == 8  # the caller's policy is untouched
    out = tmp_path / "r.json"
    res = _invoke(["policy", "eval", "--ckpt", str(pusht_ckpt), "--env", "pusht", "--episodes", "1", "--json",
                   str(out), "--max-steps", "12", "--action-steps", "3", "--triple", "1:euler:ode"])
    assert res.exit_code == 0, res.output
    assert json.loads(out.read_text())["per_episode"][0]["calls"] == 4
    bad = ["policy", "eval", "--ckpt", str(pusht_ckpt), "--env", "pusht", "--json", str(tmp_path / "bad.json")]
    res = _invoke([*bad, "--action-steps", "0"])  # below the setting's own bound: the option refuses it
    assert res.exit_code == 2 and "--action-steps" in res.output
    res = _invoke([*bad, "--action-steps", "16"])  # horizon 16, 2 observed steps: 1..15 for this checkpoint
    assert isinstance(res.exception, CliError) and "--action-steps: must be an integer in 1..15" in str(res.exception)
    assert not (tmp_path / "bad.json").exists()
