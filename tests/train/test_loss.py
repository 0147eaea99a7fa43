"""The weighted flow-matching loss (Eqs. 7-8) against hand-computed values."""

import pytest
import torch

from flowkit.train.loss import flow_matching_path, loss_weights, weighted_mse

KW = dict(occluded_flow_weight=0.1, magnitude_scale_m=0.005, magnitude_cap=3.0)


def _case():
    # B=1, K=3, H=1. q0 visible, |d| = 5 mm; q1 occluded, |d| = 20 mm; q2 has no valid label.
    target = torch.tensor([[[[0.003, 0.004, 0.0, 0.8]], [[0.0, 0.0, 0.02, 0.0]], [[9.0, 9.0, 9.0, 9.0]]]])
    valid = torch.tensor([[[1.0], [1.0], [0.0]]])
    vis = torch.tensor([[1.0, 0.0, 1.0]])
    return target, valid, vis


def test_weights_by_hand():
    w = loss_weights(*_case(), **KW)
    assert w.shape == (1, 3, 1, 4)
    # q0: min(1 + 5/5, 3) = 2 on flow, 1 on contact; q1: 0.1 * min(1 + 20/5, 3) = 0.3 on flow, contact kept at 1.
    assert torch.allclose(w[0, 0, 0], torch.tensor([2.0, 2.0, 2.0, 1.0]))
    assert torch.allclose(w[0, 1, 0], torch.tensor([0.3, 0.3, 0.3, 1.0]))
    assert torch.equal(w[0, 2, 0], torch.zeros(4))  # invalid: excluded entirely


def test_weighted_loss_equals_hand_computed_value():
    target, valid, vis = _case()
    w = loss_weights(target, valid, vis, **KW)
    err = torch.tensor([[[[1.0, 1.0, 1.0, 2.0]], [[0.0, 0.0, 3.0, 1.0]], [[100.0, 100.0, 100.0, 100.0]]]])
    pred = torch.zeros_like(err)
    loss = weighted_mse(pred, err, w)
    # numerator 2*(1+1+1) + 1*4 + 0.3*9 + 1*1 = 13.7; total weight 2*3 + 1 + 0.3*3 + 1 = 8.9
    assert loss.item() == pytest.approx(13.7 / 8.9, rel=1e-6)


def test_sample_valid_drops_a_whole_sample_and_cap_one_disables_magnitude():
    target, valid, vis = _case()
    t2, v2, vis2 = torch.cat([target, target]), torch.cat([valid, valid]), torch.cat([vis, vis])
    w = loss_weights(t2, v2, vis2, **{**KW, "magnitude_cap": 1.0}, sample_valid=torch.tensor([1.0, 0.0]))
    assert torch.equal(w[1], torch.zeros_like(w[1]))
    assert torch.allclose(w[0, 0, 0, :3], torch.ones(3))


def test_flow_matching_path_endpoints_and_velocity():
    y, eps = torch.randn(2, 3, 4, 4), torch.randn(2, 3, 4, 4)
    y0, u = flow_matching_path(y, eps, torch.zeros(2))
    y1, _ = flow_matching_path(y, eps, torch.ones(2))
    ym, _ = flow_matching_path(y, eps, torch.tensor([0.25, 0.75]))
    assert torch.allclose(y0, eps) and torch.allclose(y1, y) and torch.allclose(u, y - eps)
    assert torch.allclose(ym[1], 0.25 * eps[1] + 0.75 * y[1])
