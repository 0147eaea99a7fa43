"""Known-answer tests of the PointNet++ primitives."""

import torch

from flowkit.model.pointnet2 import (
    PointNet2Backbone,
    ball_query,
    farthest_point_sample,
    gather_points,
    three_nn_interpolate,
)


def test_fps_on_a_line_picks_ends_then_middle():
    x = torch.zeros(1, 11, 3)
    x[0, :, 0] = torch.arange(11.0)
    assert farthest_point_sample(x, 3)[0].tolist() == [0, 10, 5]


def test_fps_indices_are_distinct():
    idx = farthest_point_sample(torch.randn(2, 50, 3), 20)
    for b in range(2):
        assert len(set(idx[b].tolist())) == 20


def test_ball_query_stays_in_radius_and_pads_with_nearest():
    pts = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [5.0, 0, 0]]])
    centres = torch.tensor([[[0.0, 0, 0], [5.0, 0, 0]]])
    idx = ball_query(pts, centres, radius=0.15, k=3)
    assert sorted(idx[0, 0].tolist()) == [0, 0, 1]  # 0.2 is outside, padded with nearest (itself)
    assert idx[0, 1].tolist() == [3, 3, 3]


def test_three_nn_interpolation_is_exact_at_sources_and_averages_between():
    src = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]])
    feat = torch.tensor([[[0.0], [2.0]]])
    out = three_nn_interpolate(torch.tensor([[[0.0, 0, 0], [0.5, 0, 0]]]), src, feat, k=2)
    assert torch.allclose(out[0, :, 0], torch.tensor([0.0, 1.0]), atol=1e-5)


def test_gather_points_shapes():
    x = torch.randn(2, 10, 4)
    idx = torch.randint(0, 10, (2, 3, 5))
    out = gather_points(x, idx)
    assert out.shape == (2, 3, 5, 4)
    assert torch.equal(out[1, 2, 4], x[1, idx[1, 2, 4]])


def test_backbone_gives_per_point_features():
    net = PointNet2Backbone((16, 4), (0.1, 0.2), (8, 4), (16, 16), width=24)
    feats, first = net(torch.randn(3, 40, 3) * 0.05)
    assert feats.shape == (3, 40, 24)
    assert first.shape == (3, 16)
    assert torch.isfinite(feats).all()


def test_propagation_at_a_subset_equals_the_rows_of_the_full_output():
    torch.manual_seed(0)
    net = PointNet2Backbone((32, 8), (0.01, 0.02), (8, 8), (16, 32), width=24)
    x = torch.randn(2, 100, 3) * 0.01
    xyzs, feats, _ = net.abstract(x)
    full = net.propagate(xyzs, feats)
    at = torch.tensor([[5, 0, 99, 5], [1, 2, 3, 50]])
    assert torch.allclose(net.propagate(xyzs, feats, at), gather_points(full, at), atol=1e-6)
