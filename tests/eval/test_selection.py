"""Baselines' selection rules on hand-made predictions with known answers (those tests/train does not cover)."""

import numpy as np

from flowkit.eval.object_flow import flow_contact
from flowkit.train.metrics import select_grasp_points


def _two_blobs():
    """K=12 queries: six near x = 0 and six near x = 0.1 m (1 mm apart); |flow_H| largest in each blob's middle."""
    q = np.zeros((12, 3))
    q[:6, 0] = np.arange(6) * 0.001
    q[6:, 0] = 0.1 + np.arange(6) * 0.001
    flow = np.zeros((12, 3, 3))
    flow[:, -1, 2] = [1, 2, 9, 8, 2, 1, 1, 2, 7, 6, 2, 1]  # mm-scale ranks, only the order matters
    flow *= 1e-3
    return q, flow


def test_max_flow_with_two_points_takes_the_top_k_mean_of_each_cluster():
    q, flow = _two_blobs()
    pts = select_grasp_points("max_flow", q, flow, np.zeros((12, 3)), n_points=2, top_k=2)
    # each cluster: the mean of its two largest |flow|: x = (2 + 3) / 2 mm and 100 + (2 + 3) / 2 mm
    np.testing.assert_allclose(pts[:, 0], [0.0025, 0.1025], atol=1e-12)  # strongest cluster (flow 9) first


def test_random_with_two_points_draws_two_distinct_usable_queries():
    q, flow = _two_blobs()
    q[0] = np.nan  # padding is never drawn
    for s in range(20):
        pts = select_grasp_points("random", q, flow, np.zeros((12, 3)), n_points=2, rng=np.random.default_rng(s))
        assert pts.shape == (2, 3) and np.isfinite(pts).all() and not np.allclose(pts[0], pts[1])


def test_object_flow_pseudo_contact_marks_the_queries_around_the_largest_flow():
    q, flow = _two_blobs()
    valid = np.ones(12, bool)
    c = flow_contact(q, flow, valid, n_points=1, radius_m=0.0011, top_k=2)
    # one grasp point at x = 2.5 mm: the queries within 1.1 mm are x = 2 and 3 mm, at every horizon step
    assert c.shape == (12, 3)
    np.testing.assert_array_equal(np.flatnonzero(c[:, 0]), [2, 3])
    assert (c[:, 0] == c[:, 2]).all()
    two = flow_contact(q, flow, valid, n_points=2, radius_m=0.0011, top_k=2)
    np.testing.assert_array_equal(np.flatnonzero(two[:, 0]), [2, 3, 8, 9])
    # a radius below the query spacing still marks the nearest query of the grasp point
    tight = flow_contact(q, flow, valid, n_points=1, radius_m=1e-5, top_k=1)
    np.testing.assert_array_equal(np.flatnonzero(tight[:, 0]), [2])
    # invalid queries are never marked, even when their flow is the largest
    valid[2] = False
    np.testing.assert_array_equal(np.flatnonzero(flow_contact(q, flow, valid, n_points=1, radius_m=1e-5, top_k=1)[:, 0]),
                                  [3])
