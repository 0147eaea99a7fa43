"""Contact-flow targets (Eqs. 1-2) and quality figures on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.dataset.targets import contact_flow_targets, episode_quality, episode_targets, rising_edges
from flowkit.errors import InputError


def test_contact_flow_targets_hand_computed():
    # T=4, K=2, H=2. Query 0 moves +1 cm in x per frame; query 1 is uncovered at t=2.
    q = np.array(
        [
            [[0.00, 0, 0], [0.0, 0.00, 0]],
            [[0.01, 0, 0], [0.0, 0.02, 0]],
            [[0.02, 0, 0], [np.nan, np.nan, np.nan]],
            [[0.03, 0, 0], [0.0, 0.06, 0]],
        ]
    )
    cov = np.array([[1, 1], [1, 1], [1, 0], [1, 1]], dtype=bool)
    c = np.array([[0.0, 0.1], [0.2, 0.3], [0.4, 0.5], [0.6, 0.7]])
    targets, valid = contact_flow_targets(q, cov, c, 2)
    assert targets.shape == (4, 2, 2, 4) and targets.dtype == np.float32
    assert valid.shape == (4, 2, 2) and valid.dtype == bool

    expected_valid = np.array(
        [
            [[1, 1], [1, 0]],  # t=0: q1 at t+2=2 uncovered
            [[1, 1], [0, 1]],  # t=1: q1 at t+1=2 uncovered; t+2=3 fine
            [[1, 0], [0, 0]],  # t=2: t+2=4 outside; q1 uncovered at t
            [[0, 0], [0, 0]],  # t=3: nothing inside the episode
        ],
        dtype=bool,
    )
    np.testing.assert_array_equal(valid, expected_valid)
    np.testing.assert_allclose(targets[0, 0, 0], [0.01, 0, 0, 0.2], atol=1e-7)
    np.testing.assert_allclose(targets[0, 0, 1], [0.02, 0, 0, 0.4], atol=1e-7)
    np.testing.assert_allclose(targets[0, 1, 0], [0, 0.02, 0, 0.3], atol=1e-7)
    np.testing.assert_allclose(targets[1, 1, 1], [0, 0.04, 0, 0.7], atol=1e-7)
    np.testing.assert_allclose(targets[2, 0, 0], [0.01, 0, 0, 0.6], atol=1e-7)
    assert np.isfinite(targets).all()
    assert (targets[~valid] == 0).all()


def test_contact_flow_targets_horizon_longer_than_episode():
    q = np.zeros((2, 1, 3))
    q[1, 0, 2] = 0.5
    targets, valid = contact_flow_targets(q, np.ones((2, 1), bool), np.array([[0.0], [1.0]]), 5)
    assert valid.sum() == 1 and valid[0, 0, 0]
    np.testing.assert_allclose(targets[0, 0, 0], [0, 0, 0.5, 1.0])


def test_contact_flow_targets_rejects_covered_nan_and_bad_shapes():
    q = np.zeros((3, 2, 3))
    q[1, 0] = np.nan
    with pytest.raises(InputError, match="query 0 is marked covered at frame 1"):
        contact_flow_targets(q, np.ones((3, 2), bool), np.zeros((3, 2)), 2)
    with pytest.raises(InputError, match="coverage"):
        contact_flow_targets(np.zeros((3, 2, 3)), np.ones((3, 3), bool), np.zeros((3, 2)), 2)
    with pytest.raises(InputError, match="horizon"):
        contact_flow_targets(np.zeros((3, 2, 3)), np.ones((3, 2), bool), np.zeros((3, 2)), 0)


def test_rising_edges_and_quality():
    assert rising_edges(np.array([0.0, 0.6, 0.7, 0.2, 0.9, 0.9, 0.1])) == 2
    assert rising_edges(np.array([0.8, 0.1, 0.6])) == 2  # starting in contact counts
    assert rising_edges(np.array([0.5, 0.5])) == 0  # strictly above the threshold
    vis = np.array([[1, 1, 1, 1], [1, 0, 1, 0]], dtype=np.float32)
    contact = np.array([[0.0, 0.7, 0.0, 0.0], [0.0, 0.0, 0.0, 0.2]])
    q = episode_quality(vis, contact, valid=np.array([[[1, 0]], [[0, 0]]]))
    assert q["queries_lost"] == 0.5
    assert q["mean_visibility"] == 0.75
    assert q["contact_events"] == 1
    assert q["valid_target_fraction"] == 0.25


def test_episode_targets_keep_contact_of_a_query_hidden_by_the_grasp():
    # T=5, K=3, H=2. Query 0 is tracked throughout; query 1 is covered at t=0,1, then hidden by the
    # closing jaw (t>=2) while Eq. (4) holds its contact at 0.6; query 2 is first covered at t=3.
    nan = np.nan
    q = np.array(
        [
            [[0.00, 0, 0], [0.0, 0.01, 0], [nan, nan, nan]],
            [[0.01, 0, 0], [0.0, 0.02, 0], [nan, nan, nan]],
            [[0.02, 0, 0], [nan, nan, nan], [nan, nan, nan]],
            [[0.03, 0, 0], [nan, nan, nan], [0.0, 0.0, 0.05]],
            [[0.04, 0, 0], [nan, nan, nan], [0.0, 0.0, 0.06]],
        ]
    )
    cov = np.isfinite(q).all(-1)
    c = np.array([[0, 0.0, 0], [0, 0.3, 0], [0, 0.6, 0], [0, 0.6, 0.1], [0, 0.6, 0.2]])
    tg = episode_targets(q, cov, c, 2)

    # q_t written for the model: held at the last covered position, 0 before the first one.
    np.testing.assert_array_equal(tg.known, [[1, 1, 0], [1, 1, 0], [1, 1, 0], [1, 1, 1], [1, 1, 1]])
    np.testing.assert_allclose(tg.queries_m[4, 1], [0.0, 0.02, 0.0])  # held since t=1
    np.testing.assert_array_equal(tg.queries_m[2, 2], [0, 0, 0])
    np.testing.assert_allclose(tg.queries_m[3, 2], [0, 0, 0.05], atol=1e-7)

    # Displacement needs the track at t and t+h: query 1 only at (t=0, h=1).
    np.testing.assert_array_equal(tg.flow_valid[:, 1], [[1, 0], [0, 0], [0, 0], [0, 0], [0, 0]])
    # Contact is defined while hidden: valid wherever the query is known at t and t+h < T.
    np.testing.assert_array_equal(tg.contact_valid[:, 1], [[1, 1], [1, 1], [1, 1], [1, 0], [0, 0]])
    np.testing.assert_array_equal(tg.contact_valid[:, 2], [[0, 0], [0, 0], [0, 0], [1, 0], [0, 0]])
    np.testing.assert_allclose(tg.targets[1, 1, :, 3], [0.6, 0.6])  # c_2, c_3 of the hidden query
    np.testing.assert_allclose(tg.targets[0, 1, 1], [0, 0, 0, 0.6])  # contact kept, displacement 0
    np.testing.assert_allclose(tg.targets[0, 1, 0], [0, 0.01, 0, 0.3], atol=1e-7)
    np.testing.assert_allclose(tg.targets[3, 2, 0], [0, 0, 0.01, 0.2], atol=1e-7)
    # Exactly 0 wherever a channel is invalid (the dataset schema's zero_where).
    assert not tg.targets[..., :3][~tg.flow_valid].any() and not tg.targets[..., 3][~tg.contact_valid].any()
    # The old builder drops exactly the contact of the hidden query.
    _, old_valid = contact_flow_targets(q, cov, c, 2)
    np.testing.assert_array_equal(old_valid, tg.flow_valid)
    assert tg.contact_valid[:, 1].sum() == 7 and (tg.contact_valid & ~old_valid)[:, 1].sum() == 6
