"""Back-projection and the frame chain rectified-left camera -> world -> canonical object frame.

The canonical object frame (paper Sec. III-A) has the world's orientation and its origin at the centroid
of the object's initial point cloud: ``T_world_obj = (I, center(P_0^world))``. So a world point maps
into it by a translation only, ``x_obj = x_world - origin_world_m``.
"""

from __future__ import annotations

import numpy as np


def backproject(uv: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole inverse projection of pixels at known depth.

    Args:
        uv: (..., 2) float (u, v) pixel coordinates in the image of intrinsics ``K``.
        depth_m: (...) z along the optical axis, metres; NaN gives NaN.
        K: (3, 3) intrinsics, pixels (skew allowed).

    Returns:
        (..., 3) float64 points in that camera's frame (x right, y down, z forward), metres.
    """
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(depth_m, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - s * y) / fx
    return np.stack([x * z, y * z, z], axis=-1)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply the (4, 4) rigid transform ``T`` to (..., 3) points; NaN points stay NaN."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def object_origin_world(points_world_m: np.ndarray) -> np.ndarray:
    """Origin of the canonical object frame: centroid of the initial object point cloud ``^wP_0``.

    Args:
        points_world_m: (N, 3) object points in the world frame, metres; non-finite rows are ignored.

    Returns:
        (3,) float64 ``center(^wP_0)`` in the world frame, metres.

    Raises:
        ValueError: when no finite point is given.
    """
    p = np.asarray(points_world_m, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if p.shape[0] == 0:
        raise ValueError("the initial object point cloud is empty")
    return p.mean(axis=0)


def world_to_object(points_world_m: np.ndarray, origin_world_m: np.ndarray) -> np.ndarray:
    """World -> canonical object frame (identity rotation): ``x_obj = x_world - origin_world_m``.

    Args:
        points_world_m: (..., 3) points in the world frame, metres.
        origin_world_m: (3,) object-frame origin in the world frame, metres.

    Returns:
        (..., 3) float64 points in the object frame, metres.
    """
    return np.asarray(points_world_m, dtype=np.float64) - np.asarray(origin_world_m, dtype=np.float64)


def T_world_object(origin_world_m: np.ndarray) -> np.ndarray:
    """(4, 4) pose of the canonical object frame in the world, ``(I, origin_world_m)``."""
    T = np.eye(4)
    T[:3, 3] = np.asarray(origin_world_m, dtype=np.float64)
    return T
