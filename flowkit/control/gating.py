"""Contact to gripper action (paper Sec. III-D): onset, fixed-radius clusters, arm assignment, grasp point.

A FREE arm's grasp comes from the predicted contact alone:

1. :func:`first_onset_step`: the first horizon step at which some valid query's contact exceeds
   ``tau_on`` (``exists i: c^i > tau_on``).
2. :func:`fixed_radius_clusters`: the grasping queries at that step, clustered so that two queries closer
   than ``r_c`` share a cluster, transitively (connected components of the ``r_c`` graph).
3. :func:`assign_clusters_to_arms`: clusters go to arms by proximity (a linear assignment on Euclidean
   distances); with more clusters than arms, the clusters of highest contact win.
4. :func:`grasp_point`: the query of highest contact in a cluster, ``q^max``.

Horizon index convention: ``contact[:, j]`` is ``c_{t+j+1}``, i.e. index 0 is the next step.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


def first_onset_step(contact: np.ndarray, valid: np.ndarray, tau_on: float) -> int | None:
    """The first horizon index at which some valid query's contact exceeds ``tau_on``.

    Args:
        contact: (K, H) predicted contact ``c_{t+1..t+H}`` in [0, 1].
        valid: (K,) bool; invalid queries never trigger.
        tau_on: grasp threshold (strict: ``c > tau_on``).

    Returns:
        The index ``j`` in ``[0, H)`` (horizon step ``h = j + 1``), or None when nothing exceeds it.
    """
    c = np.asarray(contact, dtype=np.float64)
    v = np.asarray(valid, dtype=bool).reshape(-1)
    if c.ndim != 2 or c.shape[0] != v.shape[0]:
        raise ValueError(f"first_onset_step: contact {c.shape} must be (K, H) with K = len(valid) = {v.shape[0]}")
    above = (c > tau_on) & v[:, None]
    steps = np.flatnonzero(above.any(axis=0))
    return int(steps[0]) if steps.size else None


def fixed_radius_clusters(points: np.ndarray, radius: float) -> np.ndarray:
    """Labels of the fixed-radius clustering: points closer than ``radius`` share a cluster, transitively.

    Args:
        points: (n, 3) positions, metres.
        radius: r_c, metres; a pair at exactly ``radius`` is not linked (strictly closer).

    Returns:
        (n,) int labels ``0..C-1``, numbered in order of each cluster's first point.
    """
    pts = np.asarray(points, dtype=np.float64)
    n = pts.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(pts).query_pairs(radius, output_type="ndarray")
    if pairs.size:
        dist = np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1)
        pairs = pairs[dist < radius]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else coo_matrix((n, n))
    _, raw = connected_components(graph, directed=False)
    # Renumber by first appearance so labels do not depend on scipy's internal order.
    _, first = np.unique(raw, return_index=True)  # labels are 0..C-1, first[l] = first point of label l
    rank = np.empty(first.size, dtype=np.int64)
    rank[np.argsort(first)] = np.arange(first.size)
    return rank[raw]


def assign_clusters_to_arms(
    cluster_points: np.ndarray, arm_points: np.ndarray, cluster_contact: np.ndarray | None = None
) -> dict[int, int]:
    """Clusters to arms by proximity: a minimum total Euclidean distance assignment.

    Args:
        cluster_points: (C, 3) one point per cluster (its grasp point), metres.
        arm_points: (A, 3) one point per arm (its jaw midpoint), same frame.
        cluster_contact: (C,) each cluster's max contact; with ``C > A`` only the ``A`` clusters of highest
            contact take part (ties: lower index first). None: all equal.

    Returns:
        ``{cluster index: arm index}``; with ``C < A`` some arms are unassigned, with ``C > A`` some clusters.
    """
    cp = np.asarray(cluster_points, dtype=np.float64).reshape(-1, 3)
    ap = np.asarray(arm_points, dtype=np.float64).reshape(-1, 3)
    C, A = cp.shape[0], ap.shape[0]
    if C == 0 or A == 0:
        return {}
    idx = np.arange(C)
    if C > A:
        score = np.zeros(C) if cluster_contact is None else np.asarray(cluster_contact, dtype=np.float64).reshape(C)
        idx = np.sort(np.argsort(-score, kind="stable")[:A])
    cost = np.linalg.norm(cp[idx][:, None, :] - ap[None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(cost)
    return {int(idx[r]): int(c) for r, c in zip(rows, cols)}


def grasp_point(indices: np.ndarray, contact: np.ndarray, points: np.ndarray | None = None, *,
                tie_tol: float = 1e-3) -> int:
    """``q^max``: the query of highest contact among ``indices``.

    Contact often plateaus (Eq. 3's ``d_prox`` gives every query within it the same evidence), so several
    queries share the maximum. With ``points`` given, the tie (contact within ``tie_tol`` of the maximum) is
    broken by the query nearest the tied queries' centroid: the middle of the plateau, where the demonstrating jaw
    was. Without ``points``: the first of the tied queries in ``indices``.

    Args:
        indices: (m,) query indices of one cluster, m >= 1.
        contact: (K,) contact of every query at the onset step.
        points: (K, 3) query positions at the onset step, or None.
        tie_tol: contact difference that counts as a tie.

    Returns:
        The query index (an element of ``indices``).
    """
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    if idx.size == 0:
        raise ValueError("grasp_point: empty cluster")
    c = np.asarray(contact, dtype=np.float64)[idx]
    if points is None:
        return int(idx[int(np.argmax(c))])
    tied = idx[c >= c.max() - tie_tol]
    if tied.size == 1:
        return int(tied[0])
    p = np.asarray(points, dtype=np.float64)[tied]
    return int(tied[int(np.argmin(np.linalg.norm(p - p.mean(axis=0), axis=1)))])


def clusters_of(candidates: np.ndarray, points: np.ndarray, radius: float, min_size: int) -> list[np.ndarray]:
    """The fixed-radius clusters of the query indices ``candidates`` at ``points`` (K, 3).

    Returns:
        A list of (m,) index arrays (subsets of ``candidates``), each of at least ``min_size`` queries, in
        order of their first candidate.
    """
    cand = np.asarray(candidates, dtype=np.int64).reshape(-1)
    if cand.size == 0:
        return []
    labels = fixed_radius_clusters(np.asarray(points)[cand], radius)
    out = [cand[labels == k] for k in range(int(labels.max()) + 1)]
    return [c for c in out if c.size >= min_size]


def merge_close_clusters(clusters: list[np.ndarray], grasp_idx: list[int], points: np.ndarray, contact: np.ndarray,
                         min_separation: float) -> tuple[list[np.ndarray], list[int]]:
    """Clusters whose grasp points are nearer than ``min_separation`` are one contact region: merge them.

    Fixed-radius clustering splits one region when its queries are sparser than the radius (64 queries over a
    70 x 60 mm sheet lie ~8 mm apart, beyond ``r_c`` = 6 mm), and two fragments of one lip would send two arms to the
    same place. Greedy, in order of decreasing contact at the grasp point (ties: the earlier cluster): a cluster
    whose grasp point lies within ``min_separation`` of a kept cluster's grasp point joins that cluster (its
    queries are added; the kept grasp point stays).

    Args:
        clusters: (m_i,) query-index arrays.  grasp_idx: each cluster's grasp query (same order).
        points: (K, 3) query positions at the onset step, metres.  contact: (K,) contact at the onset step.
        min_separation: metres; two grasps closer than this are one.

    Returns:
        ``(clusters, grasp_idx)`` of the kept clusters, in their original order.
    """
    if len(clusters) < 2:
        return list(clusters), list(grasp_idx)
    pts = np.asarray(points, dtype=np.float64)
    c = np.asarray(contact, dtype=np.float64)
    order = sorted(range(len(clusters)), key=lambda i: (-c[grasp_idx[i]], i))
    kept: list[int] = []
    members: dict[int, list[np.ndarray]] = {}
    for i in order:
        near = [k for k in kept if np.linalg.norm(pts[grasp_idx[i]] - pts[grasp_idx[k]]) < min_separation]
        if near:
            members[near[0]].append(np.asarray(clusters[i], dtype=np.int64))
        else:
            kept.append(i)
            members[i] = [np.asarray(clusters[i], dtype=np.int64)]
    kept.sort()
    return [np.unique(np.concatenate(members[k])) for k in kept], [int(grasp_idx[k]) for k in kept]
