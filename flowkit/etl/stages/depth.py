"""Stage ``depth: stereo``: metric depth from disparity, and optionally per-pixel 3D points.

``depth_m = fx * baseline_m / disparity_px`` in the rectified left camera frame (z forward, x right,
y down); NaN where the disparity is invalid or outside ``[min_depth_m, max_depth_m]``. With
``store_points`` the stage also writes ``points_rect_m`` (H, W, 3), the 3D points in the rectified left
camera frame, and ``points_world_m`` (H, W, 3) in the world frame (``T_world_rect``); they are off by
default because later stages sample points sparsely from depth and two float32 point images cost
7.4 MB per 640x480 frame. :func:`points_from_depth` computes them on demand.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from flowkit.errors import ConfigError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, FrameStage, StageConfig


@dataclass(frozen=True, kw_only=True)
class DepthConfig(StageConfig):
    min_depth_m: float = 0.005
    """Depths nearer than this (metres) are invalid."""
    max_depth_m: float = 2.0
    """Depths farther than this (metres) are invalid."""
    store_points: bool = False
    """Also store per-pixel 3D points in the rectified-camera and world frames."""

    def __post_init__(self) -> None:
        if not 0 <= self.min_depth_m < self.max_depth_m:
            raise ConfigError(f"depth: need 0 <= min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}")


def depth_from_disparity(disparity_px: np.ndarray, fx_px: float, baseline_m: float, *,
                         min_depth_m: float = 0.0, max_depth_m: float = np.inf) -> np.ndarray:
    """Depth (metres, float32, NaN invalid) from disparity (pixels): Z = fx * B / d."""
    d = np.asarray(disparity_px, np.float32)
    # Divide only where the disparity is valid (masked-ROI disparity is mostly NaN), then drop depths
    # outside the range: the same float32 values as dividing everywhere and masking afterwards.
    ok = d > 0
    z = np.full(d.shape, np.nan, np.float32)
    np.divide(np.float32(fx_px * baseline_m), d, out=z, where=ok)
    z[(z < min_depth_m) | (z > max_depth_m)] = np.nan
    return z


def points_from_depth(depth_m: np.ndarray, K: np.ndarray, T: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) float32 points from a depth image with intrinsics ``K``, optionally transformed by ``T`` (4x4).

    Without ``T`` the points are in the camera frame of ``K`` (z = depth); NaN where depth is NaN.
    """
    h, w = depth_m.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    z = depth_m.astype(np.float32)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    p = np.stack([x, y, z], axis=-1)
    if T is not None:
        p = p @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
    return p.astype(np.float32)


@register_stage
class StereoDepthStage(FrameStage):
    """Depth in metres (and optionally 3D points) from the disparity stage."""

    name = "depth"
    impl = "stereo"
    version = "1"
    config_cls = DepthConfig
    inputs = ("disparity",)
    outputs = ("depth_m",)

    def process_frames(self, ctx, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        fx, b = float(ctx.rect.K_rect[0, 0]), float(ctx.rect.baseline_m)
        for frame in frames:
            z = depth_from_disparity(frame["disparity.disparity_px"], fx, b,
                                     min_depth_m=self.config.min_depth_m, max_depth_m=self.config.max_depth_m)
            out = {"depth_m": z}
            if self.config.store_points:
                out["points_rect_m"] = points_from_depth(z, ctx.rect.K_rect)
                out["points_world_m"] = points_from_depth(z, ctx.rect.K_rect, ctx.rect.T_world_rect)
            yield out
