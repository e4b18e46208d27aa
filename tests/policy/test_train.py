"""Training: windows and chunk alignment, loss falls, checkpoint round trip, exact resume, NFE accounting."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy.dataset import DatasetError, WindowDataset
from policy.episodes import EpisodeStore, EpisodeWriter
from policy.modeling_sip import CheckpointError, SIPPolicy
from policy.train import EMA, TrainConfig, TrainingCancelled, TrainingError, cosine_with_warmup, train
from policy.triple import LAST_STEPS, MODES, SOLVERS, Triple
from tests.support.policy import TINY


def _cfg(**kw) -> TrainConfig:
    base = {"epochs": 2, "batch_size": 16, "warmup_steps": 5, "checkpoint_every": 1, "policy": dict(TINY)}
    return TrainConfig(**{**base, **kw})


def test_windows_match_the_store_and_align_the_chunk(synthetic_store) -> None:
    store = EpisodeStore.open(synthetic_store)
    ds = WindowDataset(synthetic_store)
    ds.normalizer = ds.fit_normalizer()
    # Windows start one step before the episode (n_obs_steps - 1) and end when the last executed action
    # (index n_obs_steps - 1 + n_action_steps - 1) reaches the episode's last step.
    lengths = [e.length for e in store.episodes]
    assert len(ds) == sum(length - 16 + 7 + 1 + 1 for length in lengths)
    first_ep = ds.windows[ds.windows[:, 1] == 0]
    assert first_ep[0, 2] == -1 and first_ep[-1, 2] == lengths[0] - 16 + 7
    rng = np.random.default_rng(0)
    norm = ds.normalizer
    for i in rng.choice(len(ds), 20, replace=False):
        _, ep, start = ds.windows[i]
        b = ds.batch(np.array([i]))
        want_s = norm["state"].normalize(store.window("state", int(ep), int(start), 2))
        want_a = norm["action"].normalize(store.window("action", int(ep), int(start), 16))
        np.testing.assert_allclose(b["state"][0].numpy(), want_s, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(b["action"][0].numpy(), want_a, rtol=1e-6, atol=1e-6)
    # The chunk is aligned with the observation window: chunk index n_obs_steps - 1 is the action taken at
    # the last observed (current) step.
    ep0 = store.episode(0)
    i = int(np.nonzero((ds.windows[:, 1] == 0) & (ds.windows[:, 2] == 3))[0][0])
    b = ds.batch(np.array([i]))
    current_state = norm["state"].unnormalize(b["state"][0, -1].numpy())
    np.testing.assert_allclose(current_state, ep0["state"][4], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(norm["action"].unnormalize(b["action"][0, 1].numpy()), ep0["action"][4],
                               rtol=1e-5, atol=1e-5)


def test_loss_falls_on_learnable_data(synthetic_store, tmp_path) -> None:
    result = train(synthetic_store, tmp_path / "ck", _cfg(epochs=12, lr=3e-3, checkpoint_every=100))
    first = np.mean(result.losses[:10])
    last = np.mean(result.losses[-10:])
    assert last < 0.6 * first, (first, last)
    for name in ("config.json", "model.safetensors", "normalizer.json", "train_state.pt", "loss.png"):
        assert (tmp_path / "ck" / name).is_file()
    assert (tmp_path / "ck" / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("interpolant,target", [("vp", "noise"), ("gvp", "score")])
def test_other_interpolants_and_targets_train(synthetic_store, tmp_path, interpolant, target) -> None:
    result = train(synthetic_store, tmp_path / "ck", _cfg(epochs=1, interpolant=interpolant, target=target))
    assert np.isfinite(result.losses).all()
    pol = SIPPolicy.from_pretrained(tmp_path / "ck")
    assert (pol.config.interpolant, pol.config.target) == (interpolant, target)
    actions, nfe = pol.act(np.zeros((2, 2, 4), np.float32), "3:heun:sde:tweedie", torch.Generator().manual_seed(0))
    assert np.isfinite(actions).all() and nfe == 7


def test_checkpoint_round_trip_gives_identical_actions(synthetic_store, tmp_path) -> None:
    train(synthetic_store, tmp_path / "ck", _cfg(epochs=1))
    a = SIPPolicy.from_pretrained(tmp_path / "ck")
    a.save_pretrained(tmp_path / "copy")
    b = SIPPolicy.from_pretrained(tmp_path / "copy")
    obs = np.random.default_rng(0).normal(size=(3, 2, 4)).astype(np.float32)
    for triple in ("5:euler:ode", "4:heun:sde:euler"):
        xa, na = a.act(obs, triple, torch.Generator().manual_seed(7))
        xb, nb = b.act(obs, triple, torch.Generator().manual_seed(7))
        np.testing.assert_array_equal(xa, xb)
        assert na == nb
    # The saved weights are the EMA copy, not the raw ones.
    state = torch.load(tmp_path / "ck" / "train_state.pt", weights_only=True)
    raw = state["model"]
    ema = a.state_dict()
    assert any(not torch.equal(raw[k], ema[k]) for k in raw if raw[k].is_floating_point())


def test_act_returns_the_chunk_from_the_current_step(synthetic_store, tmp_path) -> None:
    train(synthetic_store, tmp_path / "ck", _cfg(epochs=1))
    pol = SIPPolicy.from_pretrained(tmp_path / "ck")
    obs = np.zeros((2, 2, 4), np.float32)
    chunk, _ = pol.sample_chunk(obs, "3:euler:ode", torch.Generator().manual_seed(1))
    actions, _ = pol.act(obs, "3:euler:ode", torch.Generator().manual_seed(1))
    assert chunk.shape == (2, 16, 2)
    np.testing.assert_array_equal(actions, chunk[:, 1:9])


def test_nfe_accounting_equals_triple_nfe(synthetic_store, tmp_path) -> None:
    train(synthetic_store, tmp_path / "ck", _cfg(epochs=1))
    pol = SIPPolicy.from_pretrained(tmp_path / "ck")
    calls = {"n": 0}
    inner = pol.net.forward

    def counting(*args, **kwargs):
        calls["n"] += 1
        return inner(*args, **kwargs)

    pol.net.forward = counting  # count real network calls, compare with what act() reports
    obs = np.zeros((2, 2, 4), np.float32)
    for steps in (1, 3):
        for solver in SOLVERS:
            for mode in MODES:
                for last in LAST_STEPS:
                    t = Triple(steps, solver, mode, last)
                    calls["n"] = 0
                    _, nfe = pol.act(obs, t, torch.Generator().manual_seed(0))
                    assert nfe == t.nfe == calls["n"], str(t)


def _states_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_resume_continues_identically(synthetic_store, tmp_path) -> None:
    full = train(synthetic_store, tmp_path / "full", _cfg(epochs=3))
    sa = torch.load(tmp_path / "full" / "train_state.pt", weights_only=True)
    steps_per_epoch = full.steps // 3
    # Cancelled (cooperative should_stop) at an epoch boundary and in the middle of an epoch, then resumed.
    for name, stop_at in (("edge", steps_per_epoch), ("mid", steps_per_epoch + 3)):
        calls = {"n": 0}

        def should_stop(stop_at: int = stop_at, calls: dict = calls) -> bool:
            calls["n"] += 1
            return calls["n"] > stop_at

        with pytest.raises(TrainingCancelled):
            train(synthetic_store, tmp_path / name, _cfg(epochs=3), should_stop=should_stop)
        again = train(synthetic_store, tmp_path / name, _cfg(epochs=3), resume=True)
        assert again.losses == full.losses, name
        sb = torch.load(tmp_path / name / "train_state.pt", weights_only=True)
        assert _states_equal(sa["model"], sb["model"]), name
        assert _states_equal(sa["ema"]["model"], sb["ema"]["model"]), name
        assert _states_equal(sa["optimizer"]["state"][0], sb["optimizer"]["state"][0]), name


def test_progress_hook_and_separate_checkpoint_dir(synthetic_store, tmp_path) -> None:
    seen: list[tuple[float, str]] = []
    train(synthetic_store, tmp_path / "final", _cfg(epochs=2), progress=lambda f, m: seen.append((f, m)),
          checkpoint_dir=tmp_path / "ckpts")
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert (tmp_path / "ckpts" / "train_state.pt").is_file()
    assert not (tmp_path / "final" / "train_state.pt").exists()  # the final folder is for use, not resume
    assert (tmp_path / "final" / "model.safetensors").is_file()


def test_init_from_starts_a_new_run_from_weights(synthetic_store, tmp_path) -> None:
    base = train(synthetic_store, tmp_path / "a", _cfg(epochs=4, lr=1e-3))
    cont = train(synthetic_store, tmp_path / "b", _cfg(epochs=1, lr=1e-3), init_from=tmp_path / "a")
    fresh = train(synthetic_store, tmp_path / "c", _cfg(epochs=1, lr=1e-3))
    assert np.mean(cont.losses) < np.mean(fresh.losses)
    assert base.steps > cont.steps


def test_bad_inputs_give_one_clear_error(synthetic_store, tmp_path) -> None:
    with EpisodeWriter(tmp_path / "noact", attrs={"env": "x"}) as w:
        w.add_episode({"state": np.zeros((5, 3), np.float32)})
    with pytest.raises(DatasetError, match="data/action"):
        WindowDataset(tmp_path / "noact")
    with pytest.raises(DatasetError, match="cannot open"):
        WindowDataset(tmp_path / "missing")
    train(synthetic_store, tmp_path / "ck", _cfg(epochs=1))
    with pytest.raises(TrainingError, match="resume it"):
        train(synthetic_store, tmp_path / "ck", _cfg(epochs=1))
    with pytest.raises(TrainingError, match="epochs"):
        train(synthetic_store, tmp_path / "x", _cfg(epochs=0))
    (tmp_path / "ck" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="model.safetensors"):
        SIPPolicy.from_pretrained(tmp_path / "ck")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        SIPPolicy.from_pretrained(tmp_path / "nothing")


def test_schedule_and_ema_follow_the_recipe() -> None:
    f = cosine_with_warmup(500, 10500)
    assert f(0) == pytest.approx(1 / 500) and f(499) == pytest.approx(1.0)
    assert f(5500) == pytest.approx(0.5) and f(10500) == pytest.approx(0.0)
    model = torch.nn.Linear(2, 2)
    ema = EMA(model, power=0.75, max_value=0.9999)
    decays = []
    for _ in range(3):
        ema.update(model)
        decays.append(ema.decay())
    assert decays[0] == 0.0 and decays[1] == pytest.approx(1 - 2 ** -0.75)
    ema.step = 10**9
    assert ema.decay() == 0.9999
