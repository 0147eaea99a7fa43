"""Least-squares rigid motion of point sets (Kabsch), used to predict occluded query points."""

from __future__ import annotations

import numpy as np


def rigid_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Rotation and translation taking ``src`` to ``dst`` in the least-squares sense (Kabsch).

    Args:
        src: (n, 3) points, any frame; dst: (n, 3) the same points after the motion, same frame; n >= 3.

    Returns:
        ``(R, t, rms)``: (3, 3) rotation (det +1), (3,) translation with ``dst ~ src @ R.T + t``, and the
        root-mean-square residual distance, in the points' unit.
    """
    a = np.asarray(src, dtype=np.float64)
    b = np.asarray(dst, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 3:
        raise ValueError(f"rigid_fit needs two (n >= 3, 3) arrays of the same shape, got {a.shape} and {b.shape}")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    H = (a - ca).T @ (b - cb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    t = cb - R @ ca
    rms = float(np.sqrt(np.mean(np.sum((a @ R.T + t - b) ** 2, axis=1))))
    return R, t, rms
