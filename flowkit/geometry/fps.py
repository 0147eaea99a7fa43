"""Farthest point sampling (FPS): the one implementation flowkit samples queries, clouds and prompt clicks with.

:func:`farthest_point_sampling` is the definition (greedy, squared Euclidean distances, lowest index wins
ties; indices in selection order): the ``queries`` stage, the simulated annotator's clicks
(:func:`flowkit.sim.record.annotate_prompts`), the synthetic training episodes and the deployment loop call
it. :func:`farthest_point_rows` gives the same selection as rows in input order and runs it in open3d's C++
``farthest_point_down_sample`` when open3d is installed (same start, same greedy rule, same tie rule; about
25x faster on 4096 -> 1024 points): the ``pointclouds`` stage's per-frame clouds.
``tests/geometry/test_fps.py`` checks that both paths, and the batched torch
:func:`flowkit.model.pointnet2.farthest_point_sample` inside the encoder, pick the same points.
"""

from __future__ import annotations

import numpy as np


def farthest_point_sampling(points: np.ndarray, k: int, *, start_index: int | None = None) -> np.ndarray:
    """Indices of ``k`` points chosen greedily so that each is as far as possible from those chosen before.

    Args:
        points: (N, D) float, any units (all axes in the same unit). Must be finite.
        k: how many to choose; ``min(k, N)`` indices are returned.
        start_index: index of the first point. ``None`` (default) starts at the point nearest the
            centroid, which makes the result independent of the order of ``points`` (up to ties).

    Returns:
        (min(k, N),) int64 indices into ``points``, in selection order. Ties (equal distances) go to the
        lowest index, so the result is deterministic.

    Cost is O(N k) time and O(N) memory.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2:
        raise ValueError(f"points must be (N, D), got shape {pts.shape}")
    n = pts.shape[0]
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    k = min(int(k), n)
    if k == 0:
        return np.zeros(0, dtype=np.int64)
    if not np.all(np.isfinite(pts)):
        raise ValueError("points must be finite (drop NaN points before sampling)")
    start = _start(pts, start_index)
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = start
    # Squared distance from every point to the nearest chosen point.
    nearest = np.sum((pts - pts[start]) ** 2, axis=1)
    for i in range(1, k):
        nxt = int(np.argmax(nearest))  # argmax returns the first maximum: lowest index wins ties
        chosen[i] = nxt
        np.minimum(nearest, np.sum((pts - pts[nxt]) ** 2, axis=1), out=nearest)
    return chosen


def farthest_point_rows(points: np.ndarray, k: int, *, start_index: int | None = None,
                        use_open3d: bool = True) -> np.ndarray:
    """The rows :func:`farthest_point_sampling` picks, in the order they appear in ``points``.

    Args:
        points: (N, 3) float, any unit. Must be finite.
        k: how many to keep; ``min(k, N)`` rows are returned.
        start_index: as in :func:`farthest_point_sampling` (``None``: the point nearest the centroid).
        use_open3d: run the selection in open3d's ``farthest_point_down_sample`` when open3d is importable.
            It returns the same rows: the same greedy rule on squared distances, the lowest index winning
            ties. The one case where the two differ, fewer distinct points than ``k`` (distances all 0, where
            open3d repeats its last pick and numpy picks index 0), always takes the numpy path.

    Returns:
        (min(k, N), 3) float64 rows of ``points``, in increasing index order.
    """
    pts = np.asarray(points, dtype=np.float64)
    if use_open3d and pts.ndim == 2 and pts.shape[1] == 3 and 0 < k < pts.shape[0] and np.all(np.isfinite(pts)):
        try:
            import open3d as o3d
        except ImportError:
            o3d = None
        if o3d is not None and np.unique(pts, axis=0).shape[0] >= k:
            start = _start(pts, start_index)
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            return np.asarray(pcd.farthest_point_down_sample(int(k), start_index=start).points)
    return pts[np.sort(farthest_point_sampling(pts, k, start_index=start_index))]


def _start(pts: np.ndarray, start_index: int | None) -> int:
    if start_index is None:
        return int(np.argmin(np.sum((pts - pts.mean(axis=0)) ** 2, axis=1)))
    if not 0 <= start_index < pts.shape[0]:
        raise ValueError(f"start_index {start_index} is outside [0, {pts.shape[0]})")
    return int(start_index)
