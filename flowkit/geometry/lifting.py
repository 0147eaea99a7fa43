"""Lifting tracked pixels of the rectified left image to 3D (paper Sec. III-B, "Flow Extraction").

Shared by the ``lift3d`` (object queries) and ``tools`` (jaw keypoints) stages so that both use exactly
the same inverse projection and the same per-point visibility rule.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowkit.geometry.frames import backproject, transform_points, world_to_object
from flowkit.geometry.sampling import bilinear_sample, window_median


@dataclass(frozen=True, kw_only=True)
class LiftParams:
    """How a tracked pixel becomes a 3D point.

    ``window_radius_px``: half-size r of the (2r+1)^2 depth window used for the consistency check.
    ``depth_tol_m``: a point is consistent when ``|z - median(window)| <= depth_tol_m``.
    ``min_valid_fraction``: and when at least this fraction of the window has valid depth.
    """

    window_radius_px: int
    depth_tol_m: float
    min_valid_fraction: float


def lift_points(
    uv: np.ndarray,
    tracked: np.ndarray,
    disparity_px: np.ndarray,
    depth_m: np.ndarray,
    *,
    K_rect: np.ndarray,
    baseline_m: float,
    T_world_rect: np.ndarray,
    origin_world_m: np.ndarray,
    params: LiftParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Lift one frame's tracked pixels into the canonical object frame.

    Inverse projection ``x_rect = z K^-1 (u, v, 1)`` with ``z = fx * B / d`` and ``d`` the disparity
    sampled bilinearly at ``(u, v)`` (invalid neighbours ignored, see
    :func:`flowkit.geometry.sampling.bilinear_sample`), then ``x_world = T_world_rect x_rect`` and
    ``x_obj = x_world - origin_world_m``.

    Args:
        uv: (M, 2) float pixels in the left rectified image, NaN when lost.
        tracked: (M,) bool, the tracker's visibility.
        disparity_px: (H, W) float disparity of the same frame, pixels, NaN where invalid.
        depth_m: (H, W) float depth of the same frame (rectified left z), metres, NaN where invalid.
        K_rect: (3, 3) rectified intrinsics, pixels. baseline_m: stereo baseline, metres.
        T_world_rect: (4, 4) rectified left camera -> world. origin_world_m: (3,) object origin in world.
        params: window and tolerance of the depth-consistency check.

    Returns:
        ``(points_obj_m, valid)``: (M, 3) float64 object-frame points, metres, NaN where invalid; (M,)
        bool, True only where the point is tracked, its disparity is valid and its depth is consistent
        with the median depth of its window (the paper's v_t^i, Eq. 4).
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    tracked = np.asarray(tracked, dtype=bool).reshape(-1) & np.all(np.isfinite(uv), axis=1)
    m = uv.shape[0]
    out = np.full((m, 3), np.nan)
    valid = np.zeros(m, dtype=bool)
    if m == 0 or not np.any(tracked):
        return out, valid
    idx = np.flatnonzero(tracked)
    d = bilinear_sample(disparity_px, uv[idx])
    fx = float(K_rect[0, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(np.isfinite(d) & (d > 0), fx * baseline_m / d, np.nan)
    med, frac = window_median(depth_m, uv[idx], radius_px=params.window_radius_px)
    ok = np.isfinite(z) & np.isfinite(med) & (np.abs(z - med) <= params.depth_tol_m)
    ok &= frac >= params.min_valid_fraction
    good = idx[ok]
    if good.size:
        p_rect = backproject(uv[good], z[ok], K_rect)
        p_world = transform_points(T_world_rect, p_rect)
        out[good] = world_to_object(p_world, origin_world_m)
        valid[good] = True
    return out, valid
