"""Shapes, masks of z_t, adaLN-Zero start, equivariance and sampling of the generator."""

import pytest
import torch

from flowkit.errors import ConfigError
from flowkit.model import ModelConfig, Normalization
from flowkit.model.generator import ContactFlowGenerator
from flowkit.model.pointnet2 import farthest_point_sample, gather_points, three_nn_interpolate
from flowkit.train.synthetic import tiny_model_config

B, N, K, H = 2, 64, 8, 4


def _inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    prev = torch.randn(B, N, 3, generator=g) * 0.02
    now = prev + 0.001
    q = torch.randn(B, K, 3, generator=g) * 0.02
    return prev, now, q


def _randomize(model, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.1)
    return model


def test_conditioning_token_count_full_and_downsampled():
    prev, now, q = _inputs()
    full = ContactFlowGenerator(tiny_model_config(cloud_tokens=0)).encode(prev, now, q)
    assert full.tokens.shape == (B, 2 * N + K, 32)
    assert full.query_features.shape == (B, K, 32)
    down = ContactFlowGenerator(tiny_model_config(cloud_tokens=16)).encode(prev, now, q)
    assert down.tokens.shape == (B, 2 * 16 + K, 32)


def test_velocity_shape_and_adaln_zero_start():
    m = ContactFlowGenerator(tiny_model_config())
    prev, now, q = _inputs()
    v = m(prev, now, q, torch.randn(B, K, H, 4), torch.rand(B))
    assert v.shape == (B, K, H, 4)
    assert torch.count_nonzero(v) == 0  # zero-initialised head and modulation: v starts at 0


def test_velocity_is_permutation_equivariant_over_queries():
    m = _randomize(ContactFlowGenerator(tiny_model_config())).eval()
    prev, now, q = _inputs()
    y, tau = torch.randn(B, K, H, 4), torch.rand(B)
    perm = torch.randperm(K)
    v = m(prev, now, q, y, tau)
    v_perm = m(prev, now, q[:, perm], y[:, perm], tau)
    assert torch.allclose(v[:, perm], v_perm, atol=1e-4)
    assert v.abs().mean() > 1e-3  # not trivially zero


def test_velocity_depends_on_tau_and_on_the_previous_cloud():
    m = _randomize(ContactFlowGenerator(tiny_model_config())).eval()
    prev, now, q = _inputs()
    y = torch.randn(B, K, H, 4)
    v0 = m(prev, now, q, y, torch.zeros(B))
    assert not torch.allclose(v0, m(prev, now, q, y, torch.ones(B)))
    assert not torch.allclose(v0, m(prev + 0.01, now, q, y, torch.zeros(B)))


def test_sample_inverts_standardization_and_clips_contact():
    norm = Normalization(mean=(0.001, -0.002, 0.003, 0.5), std=(0.002, 0.003, 0.004, 10.0))
    m = ContactFlowGenerator(tiny_model_config(), norm).eval()
    prev, now, q = _inputs()
    noise = torch.randn(B, K, H, 4)
    with torch.inference_mode():
        flow, contact = m.sample(prev, now, q, noise=noise, steps=3)
    assert flow.shape == (B, K, H, 3) and contact.shape == (B, K, H)
    # zero velocity at init: the sample is the noise, unstandardized
    expect = noise[..., :3] * torch.tensor(norm.std[:3]) + torch.tensor(norm.mean[:3])
    assert torch.allclose(flow, expect, atol=1e-6)
    assert contact.min() >= 0 and contact.max() <= 1
    assert (contact == 0).any() and (contact == 1).any()  # std 10 pushes values outside [0, 1]: clipped


def test_sample_is_deterministic_given_noise():
    m = _randomize(ContactFlowGenerator(tiny_model_config())).eval()
    prev, now, q = _inputs()
    noise = torch.randn(B, K, H, 4)
    with torch.inference_mode():
        a = m.sample(prev, now, q, noise=noise)
        b = m.sample(prev, now, q, noise=noise)
        c = m.sample(prev, now, q, noise=noise + 1)
    assert torch.equal(a[0], b[0]) and not torch.equal(a[0], c[0])
    # several samples of one observation may reuse z_t and the cross-attention cache
    with torch.inference_mode():
        cond = m.encode(prev, now, q)
        d = m.integrate(cond, noise + 1, kv=m.velocity.key_values(cond))
    assert torch.allclose(d[0], c[0], atol=1e-6) and torch.allclose(d[1], c[1], atol=1e-6)


def test_euler_steps_integrate_a_constant_velocity_exactly():
    m = ContactFlowGenerator(tiny_model_config()).eval()
    with torch.no_grad():
        m.velocity.head.bias.fill_(0.5)  # v == 0.5 everywhere: Y^1 = Y^0 + 0.5
    prev, now, q = _inputs()
    noise = torch.zeros(B, K, H, 4)
    with torch.inference_mode():
        flow, contact = m.sample(prev, now, q, noise=noise, steps=7)
    assert torch.allclose(flow, torch.full_like(flow, 0.5), atol=1e-5)
    assert torch.allclose(contact, torch.full_like(contact, 0.5), atol=1e-5)


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"width": 30, "num_heads": 4}, "num_heads"),
        ({"sa_radii": (0.01,)}, "sa_radii"),
        ({"sa_points": (8, 32), "sa_samples": (4, 4), "sa_mlp": (8, 8), "sa_radii": (0.1, 0.1)}, "sa_points"),
        ({"euler_steps": 0}, "euler_steps"),
        ({"position_scale_m": 0.0}, "position_scale_m"),
    ],
)
def test_model_config_errors_name_the_field(changes, field):
    with pytest.raises(ConfigError, match=field):
        ModelConfig(**changes)


def test_model_config_round_trip_and_unknown_fields():
    cfg = tiny_model_config(cloud_tokens=16)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="widht"):
        ModelConfig.from_dict({"widht": 3}, where="x.yaml: model")


def test_position_scale_divides_the_positions_the_embedding_sees():
    from flowkit.model.encoder import ObservationEncoder

    assert ObservationEncoder(tiny_model_config()).pos_scale == pytest.approx(4 * tiny_model_config().sa_radii[-1])
    torch.manual_seed(0)
    a = ObservationEncoder(tiny_model_config(position_scale_m=0.02))
    assert a.pos_scale == pytest.approx(0.02)
    b = ObservationEncoder(tiny_model_config(position_scale_m=0.04))
    b.load_state_dict(a.state_dict())  # the same weights: only the scale differs
    g = torch.Generator().manual_seed(1)
    cloud = 0.01 * torch.randn(1, 64, 3, generator=g)
    q = cloud[:, :4] + torch.tensor([0.017, 0.0, 0.024])
    with torch.no_grad():
        # the forward pass uses the scale: same weights and inputs, different query features
        fa, fb = a(cloud, cloud, q).query_features, b(cloud, cloud, q).query_features
        assert not torch.allclose(fa, fb, atol=1e-4)
    # a checkpoint's config.yaml from before the field loads with the old scale
    old = {k: v for k, v in tiny_model_config().to_dict().items() if k != "position_scale_m"}
    assert ModelConfig.from_dict(old).position_scale_m is None


def test_downsampled_tokens_and_query_features_match_the_full_propagation():
    m = _randomize(ContactFlowGenerator(tiny_model_config(cloud_tokens=16))).eval()
    prev, now, q = _inputs()
    enc = m.encoder
    with torch.no_grad():
        cond = enc(prev, now, q)
        clouds = torch.cat([prev, now])
        feats, _ = enc.backbone(clouds)  # all N per-point features
        idx = farthest_point_sample(clouds, 16)
        tok = gather_points(feats, idx) + enc.pos_embed(gather_points(clouds, idx) / enc.pos_scale)
        q_feat = three_nn_interpolate(q, now, feats[B:], k=enc.cfg.query_knn) + enc.pos_embed(q / enc.pos_scale)
        q_feat = q_feat + enc.state_embed.weight[0]  # every query visible: state 0 (query_state flag)
    assert torch.allclose(cond.query_features, q_feat, atol=1e-5)
    expect = enc.norm(torch.cat([tok[:B] + enc.type_embed[0], tok[B:] + enc.type_embed[1], q_feat + enc.type_embed[2]], 1))
    assert torch.allclose(cond.tokens, expect, atol=1e-5)
