"""Farthest point sampling (FPS)."""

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
    if start_index is None:
        start = int(np.argmin(np.sum((pts - pts.mean(axis=0)) ** 2, axis=1)))
    else:
        if not 0 <= start_index < n:
            raise ValueError(f"start_index {start_index} is outside [0, {n})")
        start = int(start_index)
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = start
    # Squared distance from every point to the nearest chosen point.
    nearest = np.sum((pts - pts[start]) ** 2, axis=1)
    for i in range(1, k):
        nxt = int(np.argmax(nearest))  # argmax returns the first maximum: lowest index wins ties
        chosen[i] = nxt
        np.minimum(nearest, np.sum((pts - pts[nxt]) ** 2, axis=1), out=nearest)
    return chosen
