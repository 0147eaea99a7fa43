"""Motion features P_{t-1} -> P_t in the encoder (ModelConfig.motion_scale_m)."""

import pytest
import torch

from flowkit.errors import ConfigError
from flowkit.model import ModelConfig
from flowkit.model.encoder import cloud_motion
from flowkit.model.generator import ContactFlowGenerator
from flowkit.model.pointnet2 import PointNet2Backbone
from flowkit.train.synthetic import tiny_model_config

B, N, K = 2, 64, 8


def _clouds(seed=0):
    g = torch.Generator().manual_seed(seed)
    now = torch.randn(B, N, 3, generator=g) * 0.01
    q = torch.randn(B, K, 3, generator=g) * 0.01
    return now, q


def test_cloud_motion_of_a_small_translation_is_the_translation_at_every_point():
    now, _ = _clouds()
    d = torch.tensor([0.0004, -0.0002, 0.0003])  # well below the point spacing: nearest neighbours are exact
    prev = now - d
    for at_prev in (True, False):
        assert torch.allclose(cloud_motion(prev, now, at_prev=at_prev), d.expand(B, N, 3), atol=1e-7)
    assert torch.count_nonzero(cloud_motion(now, now)) == 0  # a static object has no motion


def test_motion_features_let_pt_and_query_features_see_the_previous_cloud():
    # Without motion features z^q_t and P_t's tokens depend on P_t alone, so the velocity field sees motion
    # only by comparing positions across token sets (on needle_pickup it did not: predictions moved 0.03 mm
    # when P_{t-1} was replaced by P_t). With them, P_t's per-point inputs carry the motion.
    now, q = _clouds()
    prev = now - 0.0005
    for scale, changes in ((0.0, False), (0.001, True)):
        torch.manual_seed(0)
        enc = ContactFlowGenerator(tiny_model_config(cloud_tokens=16, motion_scale_m=scale)).encoder.eval()
        with torch.no_grad():
            moving, static = enc(prev, now, q), enc(now, now, q)
        delta = (moving.query_features - static.query_features).abs().max()
        assert (delta > 1e-3) == changes, (scale, float(delta))


def test_backbone_point_features_must_match_how_it_was_built():
    now, _ = _clouds()
    bb = PointNet2Backbone((16, 4), (0.01, 0.02), (4, 4), (8, 8), 16, point_features=3)
    feats, _ = bb(now, torch.zeros_like(now))
    assert feats.shape == (B, N, 16)
    with pytest.raises(ValueError, match="point_features=3"):
        bb(now)


def test_motion_scale_must_not_be_negative():
    with pytest.raises(ConfigError, match="motion_scale_m"):
        ModelConfig(motion_scale_m=-0.001)
    assert ModelConfig.from_dict({"motion_scale_m": 0.001}).motion_scale_m == 0.001


def test_cpu_real_preset_is_cpu_small_with_motion_features_and_no_magnitude_weight():
    from flowkit.train.config import load_preset

    small, real = load_preset("cpu_small"), load_preset("cpu_real")
    assert real.model == small.model.replace(motion_scale_m=0.001)
    assert real.loss == small.loss.replace(magnitude_cap=1.0)
    assert real.augment == small.augment and real.steps == small.steps
