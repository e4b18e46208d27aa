"""The network: shapes, the float time embedding, encoders, config validation, normaliser."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from policy.configuration_sip import SIPConfig, SIPConfigError
from policy.modeling_sip import ConditionalUnet1d, SinusoidalTimeEmbedding, SIPPolicy, SpatialSoftmax
from policy.normalize import MinMax, Normalizer, NormalizerError
from tests.support.policy import TINY


def _cfg(**kw) -> SIPConfig:
    return SIPConfig(**{"state_dim": 4, "action_dim": 2, **TINY, **kw})


def test_unet_shapes_for_several_depths() -> None:
    torch.manual_seed(0)
    for dims in ([16], [16, 32], [16, 32, 64]):
        cfg = _cfg(down_dims=dims)
        net = ConditionalUnet1d(cfg.action_dim, 10, cfg)
        x = torch.randn(3, cfg.horizon, cfg.action_dim)
        out = net(x, torch.rand(3), torch.randn(3, 10))
        assert out.shape == x.shape


def test_time_embedding_is_continuous_in_float_t() -> None:
    emb = SinusoidalTimeEmbedding(32, 1000.0)
    t = torch.tensor([0.3, 0.3 + 1e-4, 0.3 + 1e-6])
    e = emb(t)
    # Different float times give different embeddings: nothing rounds t to an integer step.
    assert not torch.allclose(e[0], e[1])
    assert (e[0] - e[2]).abs().max() < (e[0] - e[1]).abs().max()


@torch.no_grad()
def test_network_output_depends_continuously_on_t() -> None:
    torch.manual_seed(0)
    cfg = _cfg()
    net = ConditionalUnet1d(cfg.action_dim, 8, cfg).eval()
    x = torch.randn(1, cfg.horizon, cfg.action_dim)
    c = torch.randn(1, 8)
    base = net(x, torch.tensor([0.5]), c)
    gaps = []
    for delta in (1e-2, 1e-3, 1e-4, 1e-5):
        gaps.append(float((net(x, torch.tensor([0.5 + delta]), c) - base).abs().max()))
    assert all(g > 0 for g in gaps)  # an integer cast would make small steps give exactly 0
    assert gaps[0] > gaps[1] > gaps[2] > gaps[3]  # and it shrinks smoothly with the step
    assert gaps[3] < 1e-2 * gaps[0]
    # Inside one "integer step" of a t*100 cast the output still changes.
    a = net(x, torch.tensor([0.501]), c)
    b = net(x, torch.tensor([0.509]), c)
    assert not torch.allclose(a, b)


def test_spatial_softmax_finds_the_peak() -> None:
    ss = SpatialSoftmax(1, 1, 5, 5)
    with torch.no_grad():
        ss.proj.weight.fill_(1.0)
        ss.proj.bias.zero_()
    fmap = torch.zeros(1, 1, 5, 5)
    fmap[0, 0, 4, 0] = 50.0  # bottom-left corner: x = -1, y = +1
    with torch.no_grad():
        xy = ss(fmap)[0]
    assert xy[0] == pytest.approx(-1.0, abs=1e-3) and xy[1] == pytest.approx(1.0, abs=1e-3)


def test_image_policy_shapes_and_crop() -> None:
    torch.manual_seed(0)
    cfg = _cfg(obs_type="image", image_size=40, crop_size=32, image_keypoints=4, image_feature_dim=8)
    norm = Normalizer({"state": MinMax(np.zeros(4), np.ones(4)), "action": MinMax(np.zeros(2), np.ones(2))})
    pol = SIPPolicy(cfg, norm)
    obs = {"state": np.zeros((2, 2, 4), np.float32),
           "image": np.random.default_rng(0).integers(0, 255, (2, 2, 40, 40, 3), dtype=np.uint8)}
    g = torch.Generator().manual_seed(0)
    pol.train()
    crops = pol.image_encoder.crop_images(torch.rand(5, 3, 40, 40), g)
    assert crops.shape == (5, 3, 32, 32)
    cond = pol.encode(obs, generator=g)
    assert cond.shape[0] == 2
    actions, nfe = pol.act(obs, "2:euler:ode", torch.Generator().manual_seed(0))
    assert actions.shape == (2, cfg.n_action_steps, 2) and nfe == 2


def test_random_crop_is_a_real_crop() -> None:
    cfg = _cfg(obs_type="image", image_size=12, crop_size=8, image_keypoints=2, image_feature_dim=4)
    enc = SIPPolicy(cfg).image_encoder
    x = torch.arange(12 * 12, dtype=torch.float32).reshape(1, 1, 12, 12).expand(4, 3, 12, 12).contiguous()
    enc.train()
    c = enc.crop_images(x, torch.Generator().manual_seed(3))
    for i in range(4):
        top = int(c[i, 0, 0, 0]) // 12
        left = int(c[i, 0, 0, 0]) % 12
        assert torch.equal(c[i], x[i, :, top : top + 8, left : left + 8])
    enc.eval()
    centre = enc.crop_images(x, None)
    assert torch.equal(centre[0], x[0, :, 2:10, 2:10])


def test_config_validation_and_round_trip(tmp_path) -> None:
    cfg = _cfg(interpolant="vp", target="score")
    cfg.save(tmp_path)
    assert SIPConfig.load(tmp_path) == cfg
    with pytest.raises(SIPConfigError, match="interpolant"):
        _cfg(interpolant="cosine")
    with pytest.raises(SIPConfigError, match="horizon"):
        _cfg(down_dims=[16, 32, 64, 128], horizon=12)
    with pytest.raises(SIPConfigError, match="n_action_steps"):
        _cfg(n_action_steps=16)
    (tmp_path / "config.json").write_text(json.dumps({**cfg.to_dict(), "wings": 2}))
    with pytest.raises(SIPConfigError, match="unknown field"):
        SIPConfig.load(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(SIPConfigError, match="not valid JSON"):
        SIPConfig.load(tmp_path)


def test_normaliser_round_trip_and_range(tmp_path) -> None:
    rng = np.random.default_rng(0)
    data = rng.normal(size=(500, 5)) * [1, 10, 100, 0.01, 0] + [0, 5, -3, 2, 7]
    norm = Normalizer.fit({"x": data})
    n = norm["x"].normalize(data)
    assert n[:, :4].min(axis=0) == pytest.approx(-1.0) and n[:, :4].max(axis=0) == pytest.approx(1.0)
    assert np.all(n[:, 4] == 0.0)  # a constant dimension maps to 0 ...
    back = norm["x"].unnormalize(n)
    np.testing.assert_allclose(back, data, atol=1e-9)  # ... and back to its constant
    t = torch.as_tensor(data, dtype=torch.float32)
    np.testing.assert_allclose(norm["x"].unnormalize(norm["x"].normalize(t)).numpy(), data, rtol=1e-5, atol=1e-3)
    norm.save(tmp_path)
    again = Normalizer.load(tmp_path)
    np.testing.assert_array_equal(again["x"].normalize(data), n)
    with pytest.raises(NormalizerError, match="last dimension"):
        norm["x"].normalize(np.zeros((2, 3)))
    (tmp_path / "normalizer.json").write_text(json.dumps({"x": {"min": [0, 1], "max": [1, 0]}}))
    with pytest.raises(NormalizerError, match="max < min"):
        Normalizer.load(tmp_path)
