"""Sec. III-D gating: onset step, fixed-radius clusters, cluster-to-arm assignment, q^max (hand-placed points)."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.control.gating import (
    assign_clusters_to_arms,
    clusters_of,
    first_onset_step,
    fixed_radius_clusters,
    grasp_point,
)

MM = 1e-3


def test_first_onset_step_by_hand():
    contact = np.array([[0.1, 0.2, 0.7, 0.9], [0.6, 0.1, 0.1, 0.1], [0.5, 0.5, 0.5, 0.5]])
    assert first_onset_step(contact, np.array([True, True, True]), 0.5) == 0
    assert first_onset_step(contact, np.array([True, False, True]), 0.5) == 2  # invalid query 1 ignored
    assert first_onset_step(contact, np.array([False, False, True]), 0.5) is None  # 0.5 is not > 0.5
    assert first_onset_step(np.zeros((2, 3)), np.ones(2, bool), 0.5) is None
    with pytest.raises(ValueError, match=r"\(K, H\)"):
        first_onset_step(np.zeros((2, 3)), np.ones(3, bool), 0.5)


def test_chain_connects_transitively_and_far_point_stays_alone():
    # far point first, then a chain with 5 mm links (ends 15 mm apart), radius 6 mm
    pts = np.array([[40, 0, 0], [0, 0, 0], [5, 0, 0], [10, 0, 0], [15, 0, 0], [15, 5, 0]], float) * MM
    labels = fixed_radius_clusters(pts, 6 * MM)
    np.testing.assert_array_equal(labels, [0, 1, 1, 1, 1, 1])  # numbered by first appearance


def test_pair_at_exactly_the_radius_is_not_linked():
    pts = np.array([[0.0, 0, 0], [0.006, 0, 0], [0.0115, 0, 0]])
    # 0-1 exactly r_c apart (not closer), 1-2 5.5 mm apart
    np.testing.assert_array_equal(fixed_radius_clusters(pts, 0.006), [0, 1, 1])
    assert fixed_radius_clusters(np.zeros((0, 3)), 0.006).shape == (0,)


def test_clusters_of_returns_query_indices_and_drops_small_ones():
    pts = np.zeros((6, 3))
    pts[:, 0] = np.array([0, 1, 2, 20, 21, 50]) * MM
    out = clusters_of(np.array([0, 1, 2, 3, 4, 5]), pts, 3 * MM, 2)
    assert [c.tolist() for c in out] == [[0, 1, 2], [3, 4]]  # the singleton at 50 mm is dropped
    out = clusters_of(np.array([1, 4, 5]), pts, 3 * MM, 1)  # candidates only
    assert [c.tolist() for c in out] == [[1], [4], [5]]


def test_two_arms_two_clusters_and_swapped_arms():
    clusters = np.array([[-20, 0, 0], [20, 0, 0]], float) * MM
    left_right = np.array([[-30, 5, 10], [30, 5, 10]], float) * MM
    assert assign_clusters_to_arms(clusters, left_right) == {0: 0, 1: 1}
    assert assign_clusters_to_arms(clusters, left_right[::-1]) == {0: 1, 1: 0}


def test_assignment_minimises_total_distance_not_greedy():
    clusters = np.array([[0, 0, 0], [2, 0, 0]], float) * MM
    arms = np.array([[1.1, 0, 0], [3, 3, 0]], float) * MM
    # Greedy nearest-first takes cluster 1-arm 0 (0.9 mm), leaving cluster 0-arm 1 (4.24 mm): 5.14 mm.
    # The assignment pairs cluster 0-arm 0 (1.1 mm) and cluster 1-arm 1 (3.16 mm): 4.26 mm.
    assert assign_clusters_to_arms(clusters, arms) == {0: 0, 1: 1}


def test_more_clusters_than_arms_highest_contact_wins():
    clusters = np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0]], float) * MM
    arms = np.array([[1, 0, 0], [19, 0, 0]], float) * MM
    # cluster 0 sits under arm 0 but has the lowest contact: clusters 1 and 2 are grasped
    assert assign_clusters_to_arms(clusters, arms, np.array([0.55, 0.9, 0.8])) == {1: 0, 2: 1}


def test_fewer_clusters_than_arms_leaves_an_arm_unassigned():
    assert assign_clusters_to_arms(np.array([[18, 0, 0]]) * MM, np.array([[1, 0, 0], [19, 0, 0]]) * MM) == {0: 1}
    assert assign_clusters_to_arms(np.zeros((0, 3)), np.zeros((2, 3))) == {}


def test_grasp_point_is_highest_contact_of_the_cluster():
    c = np.array([0.9, 0.6, 0.8, 0.7])
    assert grasp_point(np.array([1, 2, 3]), c) == 2  # 0.9 at query 0 is not in the cluster
    with pytest.raises(ValueError, match="empty"):
        grasp_point(np.array([], dtype=int), c)
